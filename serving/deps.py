"""FastAPI dependencies and helpers every protocol router shares."""

from __future__ import annotations

import asyncio
import time

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import ClientDisconnect

from serving.errors import ClientGone, PayloadTooLarge, RequestTimeout
from serving.service import PlanService

_bearer = HTTPBearer(auto_error=False, description="API key (only with --api-key-file)")


def get_service(request: Request) -> PlanService:
    return request.app.state.service


async def authenticate(request: Request,
                       _: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """The API key's name ('' when the server runs without keys): the sequence namespace."""
    owner = get_service(request).owner_of(request.headers.get("authorization"))
    request.scope.setdefault("prismad.log", {})["key"] = owner or "-"
    return owner


def request_id(request: Request) -> str:
    return request.scope.get("prismad.request_id", "")


def arrival(request: Request) -> float | None:
    """``time.monotonic()`` when the request's headers arrived (the deadline runs from it)."""
    return request.scope.get("prismad.arrival")


def log_field(request: Request, name: str, value) -> None:
    """Add a field to the request's log line."""
    request.scope.setdefault("prismad.log", {})[name] = value


async def read_body(request: Request, limit_bytes: int) -> bytes:
    """The body, refused with 413 as soon as it exceeds ``limit_bytes`` (declared or streamed).

    It must arrive in full within ``body_timeout_s`` of the headers (408, and the connection
    closed); a client that goes away meanwhile is :class:`ClientGone` (499, no traceback).
    """
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit_bytes:
        raise PayloadTooLarge(f"body of {int(declared)} bytes is over this route's limit of "
                              f"{limit_bytes} bytes", headers={"Connection": "close"})
    limit_s = get_service(request).config.body_timeout_s
    start = arrival(request) or time.monotonic()
    chunks, size = [], 0
    try:
        async with asyncio.timeout(max(0.0, start + limit_s - time.monotonic())):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit_bytes:
                    raise PayloadTooLarge(f"body is over this route's limit of {limit_bytes} "
                                          "bytes", headers={"Connection": "close"})
                chunks.append(chunk)
    except TimeoutError:
        raise RequestTimeout(f"body: {size} bytes received in {limit_s:g} s, not the whole "
                             "body (body_timeout_s)", headers={"Connection": "close"}) from None
    except ClientDisconnect:
        raise ClientGone(f"the client closed the connection during the upload ({size} bytes "
                         "received)") from None
    return b"".join(chunks)
