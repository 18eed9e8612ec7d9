"""Ray Serve: N replicas of the PrismAD server behind Ray's HTTP proxy (the ``ray`` extra).

Each replica is one Ray actor running the same app as ``prismad serve`` (``create_app``: the
``/v1``, ``/v2``, NeuroNCAP, ``/healthz``, ``/readyz``, ``/metrics`` routes, through
``@serve.ingress``) with its own engine; sequences live in the shared Redis store
(``--state-store redis://...``), so any replica takes the next frame of any sequence and a
replica that dies or is scaled away loses none. Run it with either of::

    serve run serving.ray_app:app model=CKPT backend=torch state_store=redis://HOST:6379/0 \\
        ray_num_replicas=2
    prismad serve --ray --model CKPT --backend torch --state-store redis://HOST:6379/0 \\
        --ray-num-replicas 2

``serve run`` passes ``key=value`` arguments (the ``ServingConfig`` field names); anything not
given comes from the ``PRISMAD_*`` environment, as for ``prismad serve``. Autoscaling:
``ray_max_replicas`` > 0 turns it on between ``ray_min_replicas`` and ``ray_max_replicas``,
aiming at ``ray_target_ongoing_requests`` requests in flight per replica.

Batching (``ray_batching``): ``engine`` (the default, the faster here) keeps the engine's own
dynamic batcher in every replica; ``serve`` gathers frames with Ray Serve's ``@serve.batch``
(``max_batch_size``, ``max_queue_delay_ms``) and hands each gathered batch to the engine at once
(it still applies the sequence rules; its own wait is 0).

Every answer carries ``x-prismad-replica`` (the Ray Serve replica id). ``/metrics`` is the
replica's own registry (a scrape reaches one replica through the proxy; scrape the replicas'
pods, or use Ray's metrics, for the fleet).
"""

from __future__ import annotations

import logging
import os
import signal
import threading

from ray import serve

from serving import config as serving_config
from serving.config import ServingConfig

log = logging.getLogger("prismad.serving.ray")

APP_NAME = "prismad"
DEPLOYMENT = "PrismADReplica"

# this replica process's PlanService (one replica per actor process). Ray pickles the deployment
# class by value, so its methods reach this module through an import, never a bare global.
_SERVICE = None


def _replica_id() -> str:
    try:
        ctx = serve.get_replica_context()
        rid = getattr(ctx, "replica_id", None)
        return str(getattr(rid, "unique_id", None) or getattr(ctx, "replica_tag", "?"))
    except Exception:  # noqa: BLE001 - outside a replica
        return "?"


class _ReplicaHeader:
    """ASGI middleware: ``x-prismad-replica`` on every answer; the app's ``x-request-id`` is
    left to Ray's proxy, which adds the same id (it passes its own in), so it is not doubled."""

    def __init__(self, app, name: str):
        self.app, self.name = app, name.encode("latin-1", "replace")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_named(message):
            if message["type"] == "http.response.start":
                message["headers"] = [(k, v) for k, v in message.get("headers", [])
                                      if k.lower() != b"x-request-id"] + [
                    (b"x-prismad-replica", self.name)]
            await send(message)

        await self.app(scope, receive, send_named)


def _build_asgi_app():
    """The replica's app, built in the replica after its constructor loaded the model."""
    import serving.ray_app as this
    from serving.app import create_app

    service = this._SERVICE
    app = create_app(service.config, service=service)
    app.add_middleware(_ReplicaHeader, name=_replica_id())
    return app


def _serve_batch_service(service_cls, config: ServingConfig):
    """A PlanService whose single frames are gathered by Ray Serve's ``@serve.batch``."""

    class ServeBatchService(service_cls):
        @serve.batch(max_batch_size=config.max_batch_size,
                     batch_wait_timeout_s=config.max_queue_delay_ms / 1e3)
        async def _gathered(self, reqs):
            engine = self.require_engine()
            futures = engine.submit_all(reqs)  # all queued before the batcher takes any
            out = []
            for fut, req in zip(futures, reqs):
                if isinstance(fut, Exception):
                    out.append(fut)
                    continue
                try:
                    out.append(await engine.wait(fut, req))
                except Exception as exc:  # noqa: BLE001 - each frame its own answer
                    out.append(exc)
            return out

        async def infer(self, req, request=None):
            try:
                result = await self._gathered(req)
            finally:
                if req.hold is not None:
                    req.hold.release()
            if isinstance(result, Exception):
                raise result
            return result

    return ServeBatchService


@serve.deployment(name=DEPLOYMENT, health_check_period_s=5, health_check_timeout_s=30,
                  graceful_shutdown_timeout_s=30)
@serve.ingress(_build_asgi_app)
class PrismADReplica:
    """One replica: loads the model, warms it up and starts its engine before taking traffic
    (the constructor), then serves the app of ``prismad serve``."""

    def __init__(self, config: dict):
        import serving.ray_app as this
        from serving.service import PlanService

        cfg = ServingConfig(**config)
        if not cfg.threads:  # the replica's CPUs, not the whole machine's
            cfg = cfg.model_copy(update=dict(threads=max(1, round(cfg.ray_replica_cpus) or 1)))
        logging.basicConfig(level=cfg.log_level.upper(),
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        service_cls = PlanService
        if cfg.ray_batching == "serve":
            service_cls = _serve_batch_service(PlanService, cfg)
            cfg = cfg.model_copy(update=dict(max_queue_delay_ms=0.0))  # Serve did the waiting
        service = service_cls(cfg)
        service.start(background=False)
        if not service.ready:
            raise RuntimeError(f"the model failed to load: {service.error}")
        this._SERVICE = self.service = service
        log.info("replica %s ready (%s, state store %s, batching %s)", _replica_id(),
                 service.engine.model_id, service.store.describe(), cfg.ray_batching)

    def check_health(self):
        """Ray restarts a replica whose engine is dead or stuck (a store outage is not the
        replica's fault: /readyz reports it, the replica is kept)."""
        healthy, reason = self.service.engine.health(include_store=False)
        if not healthy:
            raise RuntimeError(reason)


def deployment_options(cfg: ServingConfig) -> dict:
    """Replica count or autoscaling, per-replica CPUs and concurrency, from the config."""
    opts = {"max_ongoing_requests": cfg.ray_max_ongoing_requests,
            "ray_actor_options": {"num_cpus": cfg.ray_replica_cpus}}
    if cfg.ray_max_replicas:
        opts["autoscaling_config"] = {
            "min_replicas": cfg.ray_min_replicas, "max_replicas": cfg.ray_max_replicas,
            "initial_replicas": max(cfg.ray_min_replicas, min(cfg.ray_num_replicas,
                                                              cfg.ray_max_replicas)),
            "target_ongoing_requests": cfg.ray_target_ongoing_requests}
    else:
        opts["num_replicas"] = cfg.ray_num_replicas
    return opts


def build(cfg: ServingConfig):
    """The Ray Serve application of ``cfg`` (bind it with ``serve.run``)."""
    # paths as the replicas see them (a replica's working directory is not the driver's)
    for name in ("model", "api_key_file"):
        value = getattr(cfg, name)
        if value and os.path.exists(value):
            cfg = cfg.model_copy(update={name: os.path.abspath(value)})
    if (cfg.ray_num_replicas > 1 or cfg.ray_max_replicas > 1) and cfg.state_store == "memory":
        log.warning("more than one replica with --state-store memory: a sequence's frames "
                    "that reach another replica restart it (state_reset); use redis://")
    return PrismADReplica.options(**deployment_options(cfg)).bind(cfg.model_dump())


def config_from_args(args: dict | None, environ=None) -> ServingConfig:
    """``serve run`` arguments (strings, ``ServingConfig`` names or flags) over the env."""
    values = {}
    for key, text in (args or {}).items():
        name = key.lstrip("-").replace("-", "_")
        if name not in ServingConfig.model_fields:
            raise ValueError(f"{key}: not a prismad serve option "
                             f"({', '.join(sorted(ServingConfig.model_fields))})")
        values[name] = text  # strings are parsed by the config's own types
    return serving_config.from_env(environ, **values)


def app(args: dict | None = None):
    """``serve run serving.ray_app:app key=value ...``: the application builder."""
    return build(config_from_args(args))


def run(cfg: ServingConfig) -> int:
    """``prismad serve --ray``: join or start Ray, run the app on ``--host``/``--port``,
    block until SIGINT/SIGTERM, then shut Serve down (replicas drain)."""
    import ray

    if cfg.ray_address:
        ray.init(address=cfg.ray_address, logging_level=cfg.log_level.upper())
    else:
        ray.init(include_dashboard=False, logging_level=cfg.log_level.upper())
    serve.start(http_options={"host": cfg.host, "port": cfg.port})
    serve.run(build(cfg), name=APP_NAME, route_prefix="/", blocking=False)
    log.info("Ray Serve app %r on http://%s:%d (%s)", APP_NAME, cfg.host, cfg.port,
             deployment_options(cfg))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    log.info("shutting Ray Serve down")
    serve.shutdown()
    if not cfg.ray_address:
        ray.shutdown()
    return 0


if __name__ == "__main__":  # python -m serving.ray_app: the environment's PRISMAD_* config
    raise SystemExit(run(serving_config.from_env(os.environ)))
