"""The app factory: the service, the protocol routers, operations endpoints, request logging.

``create_app(config)`` loads the model in the background (``/healthz`` answers at once,
``/readyz`` once the model is loaded and warmed up); tests pass ready planners.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
import uuid
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.requests import ClientDisconnect

from serving.config import ServingConfig
from serving.errors import ServingError
from serving.schemas import BatchRequest, JsonFrame
from serving.service import PlanService

access_log = logging.getLogger("prismad.serving.access")
log = logging.getLogger("prismad.serving")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:/-]{1,128}$")
_PLAIN = re.compile(r"^[\x21-\x7e]{0,256}$")  # printable ASCII without spaces or quotes' trouble


def log_value(value) -> str:
    """A log field that cannot forge a line or a field: printable ASCII as is, anything else
    (newline, space, quote, control or non-ASCII characters) as a JSON string literal."""
    text = str(value)
    if _PLAIN.match(text) and '"' not in text and "\\" not in text:
        return text
    return json.dumps(text[:256], ensure_ascii=True)


class RequestContext:
    """Pure ASGI middleware: request id in and out, the arrival time, one log line and
    metrics per request. A request the server cancels (graceful shutdown over its time) is
    answered 503 and logged, without a traceback."""

    def __init__(self, app, metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        scope["prismad.arrival"] = time.monotonic()
        headers = dict(scope.get("headers") or [])
        rid = headers.get(b"x-request-id", b"").decode("latin-1")
        if not _REQUEST_ID.match(rid):
            rid = uuid.uuid4().hex
        scope["prismad.request_id"] = rid
        status = {"code": 500, "started": False}
        t0 = time.perf_counter()

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [
                    (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except asyncio.CancelledError:  # uvicorn's graceful-shutdown time ran out
            scope.setdefault("prismad.log", {})["error"] = "cancelled_at_shutdown"
            if not status["started"]:
                status["code"] = 503
                try:
                    await send_with_id({"type": "http.response.start", "status": 503,
                                        "headers": [(b"content-type", b"application/json"),
                                                    (b"connection", b"close")]})
                    await send({"type": "http.response.body",
                                "body": b'{"detail":"the server shut down before answering"}'})
                except Exception:  # noqa: BLE001 - the connection may be gone already
                    pass
        except ClientDisconnect:  # a client gone mid-body outside read_body: no traceback
            status["code"] = 499
        except Exception:  # noqa: BLE001 - one traceback in the log, one 500 to the client
            log.exception("unexpected error")
            if not status["started"]:
                try:
                    await send_with_id({"type": "http.response.start", "status": 500,
                                        "headers": [(b"content-type", b"application/json")]})
                    await send({"type": "http.response.body",
                                "body": b'{"detail":"internal error"}'})
                except Exception:  # noqa: BLE001 - the connection may be gone already
                    pass
        finally:
            seconds = time.perf_counter() - t0
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.observe_request(label, status["code"], seconds)
            extra = " ".join(f"{k}={log_value(v)}"
                             for k, v in scope.get("prismad.log", {}).items())
            access_log.info("rid=%s %s %s %d %.1fms %s", rid, log_value(scope["method"]),
                            log_value(scope["path"]), status["code"], seconds * 1e3, extra)


def _error(status: int, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=status, headers=headers)


def create_app(config: ServingConfig, planners: list | None = None,
               service: PlanService | None = None) -> FastAPI:
    service = service or PlanService(config, planners)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        service.start(background=True)
        try:
            yield
        finally:  # uvicorn has stopped taking requests and finished the in-flight ones
            service.stop()

    app = FastAPI(title="PrismAD planner service", version="1.0", lifespan=lifespan,
                  description="Six camera images in, ego trajectory out: the PrismAD "
                              "semantic mixture-of-planners with dynamic batching and "
                              "stateful sequences.")
    app.state.service = service

    @app.exception_handler(ServingError)
    async def serving_error(request: Request, exc: ServingError):
        if exc.status >= 500 and exc.status not in (503, 504):
            log.error("request failed: %s", log_value(exc.message))
        return _error(exc.status, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        errs = jsonable_encoder(exc.errors())
        msg = "; ".join(".".join(str(p) for p in e.get("loc", ())) + ": " + e.get("msg", "")
                        for e in errs[:3])
        return _error(422, msg or "invalid request")

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception):
        log.exception("unexpected error")
        return _error(500, "internal error")

    @app.get("/healthz", tags=["operations"], summary="The process is alive")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", tags=["operations"], summary="Model loaded and warmed up",
             responses={503: {"description": "not ready"}})
    async def readyz():
        if service.ready:
            eng = service.engine
            healthy, reason = eng.health()
            if healthy:
                return {"status": "ready", "model": eng.model_id, "backend": eng.backend}
            return JSONResponse({"status": "unhealthy", "error": reason}, status_code=503)
        body = {"status": "failed" if service.error else "loading"}
        if service.error:
            body["error"] = service.error
        return JSONResponse(body, status_code=503)

    @app.get("/metrics", tags=["operations"], summary="Prometheus metrics",
             response_class=Response)
    async def metrics():
        return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    from serving.api_kserve import router as kserve_router
    from serving.api_native import router as native_router
    from serving.api_neuroncap import NeuroncapInput, router as neuroncap_router

    # the three protocol adapters (docs/ARCHITECTURE.md, "Serving")
    for router in (native_router, kserve_router, neuroncap_router):
        app.include_router(router)
    if config.viewer:  # GET /viewer and POST /v1/demo/frames
        from serving.viewer import add_viewer

        add_viewer(app)

    def openapi():
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            # the bodies the routes read themselves (limits first, then one pool job): their
            # pydantic schemas, referenced from the routes' openapi_extra
            for model in (JsonFrame, BatchRequest, NeuroncapInput):
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(js.pop("$defs", {}))
                comps[model.__name__] = js
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    app.add_middleware(RequestContext, metrics=service.metrics)
    return app
