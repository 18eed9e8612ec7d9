"""What every protocol adapter shares: the loaded model instances, the engine, the decode pool,
the API keys and the metrics. The routers (native ``/v1`` here; KServe ``/v2`` and NeuroNCAP
on top) reach it as ``request.app.state.service``.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import hashlib
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from export.planners import load_planner
from serving.config import ServingConfig
from serving.engine import Engine, EngineOptions, FrameRequest, FrameResult
from serving.errors import DeadlineExceeded, Overloaded, Unauthorized
from serving.frames import (ByteBudget, DecodeLimits, assemble_frame, decode_frame, image_pool,
                            parse_frame_body)
from serving.metrics import Metrics
from serving.schemas import FrameMeta
from serving.state_store import open_store

log = logging.getLogger("prismad.serving")


def _timeout_s(meta: FrameMeta) -> float | None:
    return None if meta.timeout_ms is None else meta.timeout_ms / 1e3


def load_planners(config: ServingConfig) -> list:
    """The budget's instances (``ServingConfig.resolved_instances``) of planners of the
    configured backend (errors: ValueError)."""
    path = Path(config.model)
    if not config.model:
        raise ValueError("--model is required (a checkpoint directory or a .onnx file)")
    if not path.exists():
        raise FileNotFoundError(2, "no such model", str(path))
    budget = config.thread_budget()
    threads, instances = budget["threads_per_instance"], budget["instances"]
    backend = config.resolved_backend()
    if backend == "onnx":
        if config.collision_check:
            raise ValueError("--collision-check applies to the torch backend; an ONNX graph has "
                             "the check from its export (prismad export --collision-check)")
        try:
            import export.ort_planner  # noqa: F401
        except ImportError as exc:
            raise ValueError(f"the onnx backend is not available ({exc}); "
                             "use --backend torch with a checkpoint directory") from None
        # spin-waiting within a run only: the decode threads share the cores with the model's
        # between runs (2 cores, six 1600x900 JPEGs then a batch-1 run, alternating processes:
        # spinning on after a run made the decode 33-40 ms instead of 21-22; no spinning at
        # all made the run 21-25 ms instead of 17-21)
        return [load_planner(path, "onnx", threads, providers=config.providers, spin_wait="run")
                for _ in range(instances)]
    if path.suffix == ".onnx":
        raise ValueError(f"{path}: an .onnx file needs --backend onnx")
    from prismad.checkpoint import DIGEST, verify_weights

    digest, verified = None, True
    if not path.is_dir() or (path / "model.safetensors").is_file():
        digest, verified = verify_weights(path)  # a mismatch: ValueError, one line
    # loaded before the warning, so an unreadable file fails in one line with nothing before it
    planners = [load_planner(path, "torch", threads, device=config.device, compile=config.compile,
                             collision_check=True if config.collision_check else None)
                for _ in range(instances)]
    if not verified:
        log.warning("%s: no %s beside the weights, so they are not verified (sha256 %s); "
                    "save the checkpoint again to add one", path, DIGEST, digest[:12])
    return planners


def load_api_keys(path: str | Path) -> dict[str, str]:
    """sha256(key) -> key name. Lines: ``name:key`` or ``key``; ``#`` comments."""
    keys = {}
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, key = line.partition(":")
        if not sep:
            name, key = "", name
        key = key.strip()
        digest = hashlib.sha256(key.encode()).hexdigest()
        keys[digest] = name.strip() or f"key-{digest[:8]}"
    if not keys:
        raise ValueError(f"{path}: no API keys in the file")
    return keys


class PlanService:
    def __init__(self, config: ServingConfig, planners: list | None = None,
                 metrics: Metrics | None = None):
        self.config = config
        self.metrics = metrics or Metrics()
        self.budget = config.thread_budget()
        self.decode_pool = ThreadPoolExecutor(self.budget["decode_workers"],
                                              thread_name_prefix="prismad-decode")
        image_pool(self.budget["total"])  # a frame's images decode on up to the whole budget
        self.api_keys = load_api_keys(config.api_key_file) if config.api_key_file else {}
        self.decode_budget = ByteBudget(int(config.max_decoded_mb_in_flight * 2**20))
        self.decode_limits = DecodeLimits(max_image_bytes=int(config.max_image_mb * 2**20),
                                          max_frame_bytes=int(config.max_frame_decoded_mb * 2**20),
                                          budget=self.decode_budget)
        self.admit_limit = config.requests_in_flight_limit()
        self.in_flight = 0  # inference requests admitted (event loop only)
        self.metrics.bind_service(self)
        self.store = open_store(config.state_store, config.state_store_prefix)  # connects lazily
        self.engine: Engine | None = None
        self.ready = False
        self.error: str | None = None
        self._planners = planners
        self._loader: threading.Thread | None = None

    # -- lifecycle ---------------------------------------------------------------------
    def start(self, background: bool = True) -> None:
        """Load (unless given), warm up, then accept frames; /readyz follows ``ready``.
        While it is ready or loading, a second call does nothing (a Ray Serve replica loads in
        its constructor, then the app's lifespan calls this again)."""
        if self.ready or (self._loader is not None and self._loader.is_alive()):
            return
        if background:
            self._loader = threading.Thread(target=self._load, name="prismad-loader", daemon=True)
            self._loader.start()
        else:
            self._load()

    def _load(self) -> None:
        try:
            t0 = time.perf_counter()
            planners = self._planners if self._planners is not None else load_planners(self.config)
            options = EngineOptions.from_config(self.config)
            if self.budget["instances"] > 1:  # a frame alone runs on every thread of the budget
                options.solo_threads = self.budget["total"]
            engine = Engine(planners, options, self.metrics, store=self.store)
            b = self.budget
            log.info("model %s (%s backend, config %s); thread budget %d: %d instance(s) x %d "
                     "model threads%s + %d decode threads; sequence state: %s", engine.model_id,
                     engine.backend, engine.cfg.name, b["total"], b["instances"],
                     b["threads_per_instance"],
                     f" (a frame alone: {options.solo_threads})" if engine.solo is not None else "",
                     b["decode_workers"], self.store.describe())
            if self.config.warmup:
                engine.warmup()
            self.engine = engine.start()
            self.ready = True
            self.metrics.ready.set(1)
            log.info("ready in %.1f s", time.perf_counter() - t0)
        except Exception as exc:  # /readyz reports it; the process keeps answering /healthz
            self.error = f"{type(exc).__name__}: {exc}"
            log.exception("model loading failed")

    def wait_ready(self, timeout: float = 60.0) -> bool:
        if self._loader is not None:
            self._loader.join(timeout)
        return self.ready

    def stop(self) -> None:
        self.ready = False
        self.metrics.ready.set(0)
        if self.engine is not None:
            self.engine.stop(drain=True, timeout=self.config.graceful_shutdown_s)
        self.decode_pool.shutdown(wait=False, cancel_futures=True)
        self.store.close()

    # -- shared by the adapters --------------------------------------------------------
    def require_engine(self) -> Engine:
        if not self.ready or self.engine is None:
            raise Overloaded("the model is not ready yet" if self.error is None
                             else f"the model failed to load: {self.error}", retry_after_s=5)
        return self.engine

    def owner_of(self, authorization: str | None) -> str:
        """The key name a request acts as ('' without keys); raises :class:`Unauthorized`."""
        if not self.api_keys:
            return ""
        scheme, _, token = (authorization or "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise Unauthorized("missing API key: send 'Authorization: Bearer <key>'",
                               headers={"WWW-Authenticate": "Bearer"})
        name = self.api_keys.get(hashlib.sha256(token.strip().encode()).hexdigest())
        if name is None:
            raise Unauthorized("invalid API key", headers={"WWW-Authenticate": "Bearer"})
        return name

    async def run_blocking(self, fn, *args, **kwargs):
        """Run CPU work (decoding, large-body parsing) in the decode pool, off the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.decode_pool, functools.partial(fn, *args, **kwargs))

    async def run_holding(self, hold, fn, *args):
        """:meth:`run_blocking` for a frame's job that holds ``hold`` (its place among the
        frames the batcher sees coming, and its sequence's slot): released here when the job
        fails; otherwise the engine releases it when it queues the frame."""
        try:
            return await self.run_blocking(fn, *args)
        except BaseException:
            hold.release()
            raise

    # -- admission and deadlines -------------------------------------------------------
    @contextlib.contextmanager
    def admit(self):
        """One inference request in flight, from before its body is read to its answer;
        beyond ``max_requests_in_flight``: 503 with Retry-After at once."""
        if self.in_flight >= self.admit_limit:
            self.metrics.admission_rejected.inc()
            raise Overloaded(f"{self.in_flight} requests in flight (max_requests_in_flight "
                             f"{self.admit_limit}); retry shortly")
        self.in_flight += 1
        try:
            yield
        finally:
            self.in_flight -= 1

    def check_deadline(self, arrival: float | None, timeout_s: float | None = None,
                       what: str = "decoding") -> None:
        """504 before ``what`` starts if the request's deadline (from arrival) has passed."""
        if arrival is None:
            return
        engine = self.require_engine()
        limit = engine.timeout_of(FrameRequest(inputs={}, timeout_s=timeout_s))
        waited = time.monotonic() - arrival
        if waited >= limit:
            self.metrics.count_frame("timeout")
            raise DeadlineExceeded(f"the deadline ({limit:.2f} s from arrival) passed before "
                                   f"{what} ({waited:.2f} s after arrival)")

    async def prepare(self, parts: dict[str, bytes], meta: FrameMeta, owner: str,
                      request_id: str = "", prefix: str = "",
                      arrival: float | None = None) -> tuple[FrameRequest, float]:
        """A parsed frame (encoded image per camera, its meta) -> the engine's request and the
        decode time (ms), decoded and assembled in one decode-pool job (``/v1/plan/batch``).

        Before decoding: the deadline from arrival is checked and the frame's sequence takes
        its slot under the per-key cap (released when the engine queues the frame, or by
        ``req.hold.release()``).
        """
        engine = self.require_engine()
        self.check_deadline(arrival, _timeout_s(meta))
        hold = engine.hold_sequence(owner, meta.sequence_id)
        return await self.run_holding(hold, self._assemble, engine, parts, meta, prefix, owner,
                                      request_id, arrival, hold)

    async def prepare_body(self, body: bytes, content_type: str, owner: str,
                           request_id: str = "", arrival: float | None = None, on_meta=None
                           ) -> tuple[FrameRequest, FrameMeta, float]:
        """A ``/v1/plan`` body (its ``Content-Type`` header as sent, checked by the route)
        -> the engine's request, its meta and the decode time (ms), in ONE decode-pool job:
        parse, validate the meta, check the deadline, name the sequence's hold, decode,
        assemble. The hold is taken in two steps (:meth:`Engine.announce_frame` here, before
        the job waits in the pool, so the batcher sees the frame coming; its sequence attached
        inside the job). ``on_meta(meta)`` is called in the job as soon as the meta is valid
        (the request's log line names the sequence even when a later step refuses the frame).
        The caller drops the body before :meth:`infer` (it is not kept while the frame waits).
        """
        engine = self.require_engine()
        hold = engine.announce_frame()
        return await self.run_holding(hold, self._frame_job, engine, body, content_type, owner,
                                      request_id, arrival, hold, on_meta)

    def _frame_job(self, engine, body, content_type, owner, request_id, arrival, hold, on_meta):
        """(decode pool) :meth:`prepare_body`'s job."""
        images, meta, prefix = parse_frame_body(body, content_type)
        del body
        if on_meta is not None:
            on_meta(meta)
        self.check_deadline(arrival, _timeout_s(meta))
        hold.attach(owner, meta.sequence_id)
        req, decode_ms = self._assemble(engine, images, meta, prefix, owner, request_id,
                                        arrival, hold)
        return req, meta, decode_ms

    def _assemble(self, engine, images, meta, prefix, owner, request_id, arrival, hold
                  ) -> tuple[FrameRequest, float]:
        """(decode pool) encoded images + meta -> the engine's request and the decode time
        (ms); ``prismad_decode_seconds`` observes it: the images from their wire encoding to
        model-size pixels and projections, for every protocol."""
        t0 = time.perf_counter()
        inputs = decode_frame(engine.cfg, images, meta, prefix, self.config.fast_decode,
                              self.decode_limits)
        seconds = time.perf_counter() - t0
        self.metrics.decode_seconds.observe(seconds)
        req = assemble_frame(engine.cfg, inputs, sequence_id=meta.sequence_id, owner=owner,
                             sequence_start=meta.sequence_start, sequence_end=meta.sequence_end,
                             timestamp_us=meta.timestamp_us, request_id=request_id,
                             timeout_s=_timeout_s(meta), arrival=arrival, hold=hold)
        return req, seconds * 1e3

    async def infer(self, req: FrameRequest, request=None) -> FrameResult:
        """Queue the frame and wait for its answer; with ``request``, a client that goes away
        first gets its frame dropped (if not started) and :class:`ClientGone` (499)."""
        try:
            engine = self.require_engine()
            fut = engine.submit(req)
        finally:
            if req.hold is not None:
                req.hold.release()
        async with watch_disconnect(request) as gone:
            return await engine.wait(fut, req, gone)


async def _until_disconnect(receive) -> None:
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return


@contextlib.asynccontextmanager
async def watch_disconnect(request):
    """A task that finishes when the client disconnects (after its body was read), or None."""
    if request is None:
        yield None
        return
    task = asyncio.ensure_future(_until_disconnect(request.receive))
    try:
        yield task
    finally:
        task.cancel()
