"""The serving engine: dynamic batcher + sequence manager, apart from any HTTP protocol.

Every protocol adapter turns its request into one :class:`FrameRequest` (model-ready tensors of
one frame, docs/ARCHITECTURE.md §4, plus the sequence fields) and calls :meth:`Engine.submit` (a
``concurrent.futures.Future``) or ``await`` :meth:`Engine.infer`.

Rules (Triton's dynamic batcher and sequence batcher, made explicit):

- One worker thread per model instance. A worker takes the first eligible frame, then waits
  until ``max_batch_size`` frames are eligible or ``max_queue_delay_ms`` have passed since that
  frame was queued, and runs them as one ``planner.plan`` call.
- A sequence is pinned to one instance (hash of its id); frames without a sequence go to any.
- A sequence has at most one frame in flight: the next frame becomes eligible once the
  previous frame's new state is stored, and queued frames of one sequence go in timestamp
  order. A frame older than the last applied one fails with 409; a frame with the *same*
  timestamp as the last applied one is a retry and gets the stored answer again (``replayed``).
- ``dt`` = (timestamp - previous timestamp) / 1e6 s, computed here, never absolute times.
  ``state_valid`` is False for ``sequence_start``, for a sequence the engine does not know
  (new, evicted or deleted) and after a gap over ``sequence_max_gap_s``; the last two say
  ``state_reset`` so a client learns its history was dropped.
- A frame that fails or misses its deadline does not advance its sequence. ``sequence_end``
  releases the state after the frame; idle sequences are evicted after
  ``sequence_idle_timeout_s``.
- Backpressure: at most ``max_queue_size`` frames wait; beyond, :class:`Overloaded` at once.
  Every accepted frame is answered: a result, or an error (deadline, stale, model failure).
- A frame's deadline runs from its arrival (``FrameRequest.arrival``: when the HTTP request
  came in, so decoding counts), not from when it reached the queue.
- One frame never stops the batcher: every step that touches one frame's data (its sequence
  decision, stacking, the model call, the commit of its answer and state) fails only that
  frame. A model answer that is not finite is that frame's error (422) and its state is not
  kept. A worker thread that dies anyway is restarted by the supervisor (the janitor thread)
  and counted; :meth:`Engine.health` says when a worker is dead or has been inside one model
  call for longer than ``request_timeout_s`` (``/readyz`` answers 503 then).
- The per-key cap on live sequences counts sequences with state, with frames queued or in a
  batch, and frames still being decoded (:meth:`Engine.hold_sequence`, taken before decoding).
"""

from __future__ import annotations

import asyncio
import bisect
import itertools
import logging
import math
import threading
import time
import zlib
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field, replace

import numpy as np

from prismad.interface import input_specs, validate_batch
from serving import limits
from serving.errors import (ClientGone, DeadlineExceeded, InvalidFrame, Overloaded, ServingError,
                            StaleFrame, TooManySequences, UnprocessableResult)

log = logging.getLogger("prismad.serving.engine")

# Inputs a frame carries (``dt`` is the engine's: it comes from the sequence's timestamps).
FRAME_INPUTS = ("images", "ego2img", "command", "ego_status", "ego2world", "top_k", "expert_mask")


@dataclass
class FrameRequest:
    """One frame, model-ready (no batch dimension), plus what the sequence rules need."""

    inputs: dict[str, np.ndarray]
    sequence_id: str | None = None
    owner: str = ""  # namespace of the sequence id (the API key's name)
    sequence_start: bool = False
    sequence_end: bool = False
    timestamp_us: int | None = None
    timeout_s: float | None = None  # at most the engine's request_timeout_s
    request_id: str = ""
    arrival: float | None = None  # engine clock (time.monotonic) when the request arrived
    hold: "SequenceHold | None" = None  # the sequence slot taken before decoding

    @property
    def sequence_key(self) -> tuple[str, str] | None:
        return None if self.sequence_id is None else (self.owner, self.sequence_id)


@dataclass
class FrameResult:
    outputs: dict[str, np.ndarray]  # docs/ARCHITECTURE.md §4 outputs of this frame, no batch dimension
    model_id: str
    state_valid: bool  # the model used this sequence's history
    state_reset: bool = False  # history was expected but dropped (unknown sequence or gap)
    reset_reason: str | None = None  # "unknown_sequence" | "gap"
    replayed: bool = False  # a retry of the last applied timestamp: the stored answer
    dt_s: float = 0.0
    queue_ms: float = 0.0
    inference_ms: float = 0.0
    batch_size: int = 0
    instance: int = 0


@dataclass
class _Item:
    req: FrameRequest
    future: Future
    id: int
    enqueued: float
    deadline: float
    instance: int | None
    key: tuple[str, str] | None
    # decided when the item is taken into a batch
    state: dict | None = None
    dt: float = 0.0
    state_valid: bool = False
    reset_reason: str | None = None
    taken: float = 0.0

    @property
    def order(self):
        return (self.req.timestamp_us, self.id)


def _retrieve(fut) -> None:
    """Mark an abandoned answer's exception as seen (no 'never retrieved' warning)."""
    if not fut.cancelled():
        fut.exception()


class SequenceHold:
    """A sequence's slot under the per-key cap, held while its frame is decoded."""

    def __init__(self, engine: "Engine | None", key):
        self.engine, self.key = engine, key

    def release(self) -> None:
        engine, self.engine = self.engine, None
        if engine is not None:
            engine._release_hold(self.key)


@dataclass
class _Sequence:
    state: dict[str, np.ndarray]  # batch-1 arrays
    last_ts: int
    last_result: FrameResult
    last_used: float


class _NullMetrics:
    def observe_batch(self, instance, size, seconds): pass
    def observe_queue(self, seconds): pass
    def count_frame(self, outcome): pass
    def count_experts(self, names, active): pass
    def count_restart(self, instance): pass
    def bind_engine(self, engine): pass


@dataclass
class EngineOptions:
    max_batch_size: int = 8
    max_queue_delay_ms: float = 5.0
    max_queue_size: int = 64
    request_timeout_s: float = 30.0
    sequence_idle_timeout_s: float = 60.0
    sequence_max_gap_s: float = 5.0
    max_sequences_per_key: int = 1024

    @classmethod
    def from_config(cls, cfg) -> "EngineOptions":
        return cls(**{f: getattr(cfg, f) for f in cls.__dataclass_fields__})


class Engine:
    def __init__(self, planners, options: EngineOptions | None = None, metrics=None,
                 clock=time.monotonic):
        planners = list(planners) if isinstance(planners, (list, tuple)) else [planners]
        if not planners:
            raise ValueError("the engine needs at least one planner")
        self.planners = planners
        self.cfg = planners[0].cfg
        self.model_id = planners[0].model_id
        self.backend = getattr(planners[0], "backend", "?")
        self.expert_names = tuple(planners[0].expert_names)
        self.options = options or EngineOptions()
        self.metrics = metrics or _NullMetrics()
        self.clock = clock
        self._fresh = planners[0].initial_state(1)
        self._specs = {s.name: s for s in input_specs(self.cfg)}
        self._cond = threading.Condition(threading.RLock())
        self._queue: dict[int, _Item] = {}  # waiting items, arrival order
        self._pending: dict[tuple, list[_Item]] = {}  # per sequence, timestamp order
        self._busy: set[tuple] = set()  # sequences with a frame in a batch
        self._dropped_in_flight: set[tuple] = set()  # deleted while a frame ran
        self._sequences: dict[tuple, _Sequence] = {}
        self._holds: dict[tuple, int] = {}  # sequences whose frames are being decoded
        self._ids = itertools.count()
        self._workers: list[threading.Thread | None] = [None] * len(planners)
        self._janitor_thread: threading.Thread | None = None
        self._in_hand: list[list[_Item]] = [[] for _ in planners]  # each worker's batch
        self._busy_since: list[float | None] = [None] * len(planners)  # in a model call since
        self._accepting = False
        self._stopping = False
        self.supervise_workers = True  # the janitor restarts dead workers (tests turn it off)
        self.calls = [0] * len(planners)  # planner calls per instance (tests, metrics)
        self.restarts = [0] * len(planners)  # workers restarted after dying, per instance
        self.metrics.bind_engine(self)

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> "Engine":
        with self._cond:
            if self._janitor_thread is not None:
                return self
            self._accepting, self._stopping = True, False
            for i in range(len(self.planners)):
                self._start_worker(i)
            self._janitor_thread = threading.Thread(
                target=self._janitor, name="prismad-sequence-janitor", daemon=True)
            self._janitor_thread.start()
        return self

    def _start_worker(self, instance: int) -> None:
        t = threading.Thread(target=self._worker, args=(instance,),
                             name=f"prismad-batcher-{instance}", daemon=True)
        self._workers[instance] = t
        t.start()

    def stop(self, drain: bool = True, timeout: float | None = 30.0) -> None:
        """Stop accepting; with ``drain`` finish every queued frame, else fail them (503)."""
        with self._cond:
            self._accepting = False
            if not drain:
                for item in list(self._queue.values()):
                    self._fail(item, Overloaded("the server is shutting down"))
            self._stopping = True
            self._cond.notify_all()
        for t in [*self._workers, self._janitor_thread]:
            if t is not None:
                t.join(timeout)
        with self._cond:  # a worker that died while draining leaves nothing unanswered
            for item in list(self._queue.values()):
                self._fail(item, Overloaded("the server is shutting down"))
        self._workers = [None] * len(self.planners)
        self._janitor_thread = None

    # -- supervision -------------------------------------------------------------------
    def supervise(self) -> int:
        """Restart dead worker threads (not while stopping); return how many were restarted."""
        restarted = 0
        with self._cond:
            if self._stopping or self._janitor_thread is None:
                return 0
            for i, t in enumerate(self._workers):
                if t is not None and not t.is_alive():
                    log.error("batcher worker %d had died; restarting it", i)
                    self.restarts[i] += 1
                    self.metrics.count_restart(i)
                    self._start_worker(i)
                    restarted += 1
        return restarted

    def health(self) -> tuple[bool, str]:
        """(healthy, reason): every worker alive and none inside one model call for longer
        than ``request_timeout_s``; the janitor (deadlines, eviction, restarts) alive."""
        if self._janitor_thread is None:
            return False, "the engine is not running"
        now = self.clock()
        problems = []
        for i, t in enumerate(self._workers):
            if t is None or not t.is_alive():
                problems.append(f"batcher {i} is not running")
                continue
            since = self._busy_since[i]
            if since is not None and now - since > self.options.request_timeout_s:
                problems.append(f"batcher {i} has been in one model call for {now - since:.1f} s "
                                f"(over request_timeout_s {self.options.request_timeout_s:g})")
        if not self._janitor_thread.is_alive():
            problems.append("the sequence janitor is not running")
        return (not problems), "; ".join(problems) or "ok"

    def warmup(self) -> None:
        """Run every instance at batch 1 and at max_batch_size (allocations, lazy init)."""
        for planner in self.planners:
            for b in sorted({1, self.options.max_batch_size}):
                inputs = {n: np.zeros(s.concrete_shape(b), s.numpy_dtype)
                          for n, s in self._specs.items()}
                inputs["ego2img"][:] = np.eye(4, dtype=np.float32)
                inputs["ego2world"][:] = np.eye(4, dtype=np.float32)
                inputs["top_k"][:] = self.cfg.default_top_k
                inputs["expert_mask"][:] = True
                planner.plan(inputs, planner.initial_state(b))

    # -- submission --------------------------------------------------------------------
    def check_frame(self, req: FrameRequest) -> None:
        """Raise :class:`InvalidFrame` naming the field if ``req`` breaks the interface."""
        missing = [n for n in FRAME_INPUTS if n not in req.inputs]
        if missing:
            raise InvalidFrame(f"missing input(s): {', '.join(missing)}")
        batch = {n: np.asarray(req.inputs[n])[None] for n in FRAME_INPUTS}
        batch["dt"] = np.zeros(1, np.float32)
        try:
            validate_batch(self.cfg, batch, self._fresh)
        except ValueError as exc:
            raise InvalidFrame(str(exc)) from None
        for n in FRAME_INPUTS:
            a = batch[n]
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise InvalidFrame(f"{n}: contains NaN or infinity")
        problem = limits.check_ego_status(batch["ego_status"][0])
        if problem:
            raise InvalidFrame(problem)
        for n, bound in (("ego2world", limits.POSE_ABS_MAX), ("ego2img", limits.EGO2IMG_ABS_MAX)):
            worst = float(np.abs(batch[n]).max(initial=0.0))
            if worst > bound:
                raise InvalidFrame(f"{n}: an entry of magnitude {worst:.3g} is outside the "
                                   f"plausible range (at most {bound:g})")
        ts = req.timestamp_us
        if ts is not None:
            if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)):
                raise InvalidFrame("timestamp_us: must be an integer (microseconds)")
            if not 0 <= int(ts) <= limits.TIMESTAMP_US_MAX:
                raise InvalidFrame(f"timestamp_us: must be between 0 and "
                                   f"{limits.TIMESTAMP_US_MAX} (int64 microseconds)")
        elif req.sequence_id is not None:
            raise InvalidFrame("timestamp_us: required for a frame of a sequence")
        if req.timeout_s is not None:
            try:
                ok = math.isfinite(float(req.timeout_s)) and float(req.timeout_s) > 0
            except (OverflowError, TypeError, ValueError):
                ok = False
            if not ok:
                raise InvalidFrame("timeout: must be a positive number of at most "
                                   f"{self.options.request_timeout_s:g} s")

    def timeout_of(self, req: FrameRequest) -> float:
        """The frame's deadline in seconds from its arrival: at most ``request_timeout_s``."""
        timeout = self.options.request_timeout_s
        if req.timeout_s is not None:
            timeout = max(0.0, min(timeout, float(req.timeout_s)))
        return timeout

    def submit(self, req: FrameRequest) -> Future:
        try:
            self.check_frame(req)
            now = self.clock()
            timeout = self.timeout_of(req)
            start = now if req.arrival is None else min(now, req.arrival)
            key = req.sequence_key
            with self._cond:
                if not self._accepting:
                    raise Overloaded("the server is not accepting frames (starting or shutting "
                                     "down)")
                if now >= start + timeout:
                    self.metrics.count_frame("timeout")
                    raise DeadlineExceeded(f"the deadline ({timeout:.2f} s from arrival) passed "
                                           "before the frame was queued")
                if len(self._queue) >= self.options.max_queue_size:
                    self.metrics.count_frame("rejected_queue_full")
                    raise Overloaded(f"queue full: {len(self._queue)} frames waiting "
                                     f"(max_queue_size {self.options.max_queue_size})")
                if key is not None and not self._known(key):
                    self._check_cap(req.owner)
                item = _Item(req=req, future=Future(), id=next(self._ids), enqueued=now,
                             deadline=start + timeout, key=key,
                             instance=None if key is None else self._instance_of(key))
                item.future.prismad_item = item.id  # engine.cancel finds the frame by it
                self._queue[item.id] = item
                if key is not None:
                    pending = self._pending.setdefault(key, [])
                    bisect.insort(pending, item, key=lambda it: it.order)
                self._cond.notify_all()
        finally:  # queued (counted as pending now) or refused: the decode-time slot is done
            if req.hold is not None:
                req.hold.release()
        return item.future

    def _known(self, key) -> bool:
        return (key in self._sequences or key in self._pending or key in self._busy
                or key in self._holds)

    def _check_cap(self, owner: str) -> None:
        """Raise :class:`TooManySequences` if ``owner`` may not start one more sequence."""
        live = {k for k in itertools.chain(self._sequences, self._pending, self._busy,
                                           self._holds) if k is not None and k[0] == owner}
        if len(live) >= self.options.max_sequences_per_key:
            raise TooManySequences(
                f"sequence_id: {len(live)} live sequences for this key (with frames in "
                f"flight; max_sequences_per_key {self.options.max_sequences_per_key}); end or "
                "delete one first")

    def hold_sequence(self, owner: str, sequence_id: str | None) -> SequenceHold | None:
        """Take a sequence's slot under the per-key cap before its frame is decoded.

        Raises :class:`TooManySequences` at once (before any decoding) when the key has no
        room; :meth:`submit` releases the hold, and so does ``hold.release()`` (idempotent).
        """
        if sequence_id is None:
            return None
        key = (owner, sequence_id)
        with self._cond:
            if not self._known(key):
                self._check_cap(owner)
            self._holds[key] = self._holds.get(key, 0) + 1
        return SequenceHold(self, key)

    def _release_hold(self, key) -> None:
        with self._cond:
            n = self._holds.get(key, 0) - 1
            if n > 0:
                self._holds[key] = n
            else:
                self._holds.pop(key, None)

    def cancel(self, fut: Future, exc: Exception | None = None) -> bool:
        """Drop a frame that has not started (its client went away); False if it has."""
        with self._cond:
            item = self._queue.get(getattr(fut, "prismad_item", -1))
            if item is None:
                return False
            self._fail(item, exc or ClientGone("the client closed the connection"))
            self._cond.notify_all()
            return True

    async def infer(self, req: FrameRequest) -> FrameResult:
        """``submit`` and wait; the engine answers by the deadline (or when its batch ends)."""
        return await self.wait(self.submit(req), req)

    async def wait(self, fut: Future, req: FrameRequest, gone=None) -> FrameResult:
        """The frame's answer. ``gone``: an awaitable that finishes when the client goes away;
        then a frame not yet in a batch is dropped and :class:`ClientGone` raised."""
        timeout = self.timeout_of(req)
        answer = asyncio.wrap_future(fut)
        waiters = {answer} if gone is None else {answer, gone}
        # The engine itself resolves every frame; this wait only guards a hung model.
        done, _ = await asyncio.wait(waiters, timeout=timeout + 10.0,
                                     return_when=asyncio.FIRST_COMPLETED)
        if answer in done:
            return answer.result()
        answer.add_done_callback(_retrieve)
        if gone is not None and gone in done:
            dropped = self.cancel(fut)
            raise ClientGone("the client closed the connection before its answer"
                             + (" (its frame was dropped)" if dropped else ""))
        raise DeadlineExceeded(f"no answer within {timeout:.1f} s")

    # -- sequences ---------------------------------------------------------------------
    def end_sequence(self, owner: str, sequence_id: str) -> bool:
        """Drop a sequence's state (DELETE); a frame in flight will not store its state."""
        key = (owner, sequence_id)
        with self._cond:
            known = self._sequences.pop(key, None) is not None
            if key in self._busy:
                self._dropped_in_flight.add(key)
                known = True
            return known or key in self._pending

    def has_sequence(self, owner: str, sequence_id: str) -> bool:
        with self._cond:
            return (owner, sequence_id) in self._sequences

    def evict_idle(self, now: float | None = None) -> int:
        now = self.clock() if now is None else now
        limit = self.options.sequence_idle_timeout_s
        with self._cond:
            idle = [k for k, s in self._sequences.items()
                    if now - s.last_used > limit and k not in self._busy and k not in self._pending
                    and k not in self._holds]
            for k in idle:
                del self._sequences[k]
        if idle:
            log.info("evicted %d idle sequence(s)", len(idle))
        return len(idle)

    @property
    def queue_depth(self) -> int:
        return len(self._queue)

    @property
    def active_sequences(self) -> int:
        return len(self._sequences)

    # -- internals ---------------------------------------------------------------------
    def _instance_of(self, key) -> int:
        return zlib.crc32(f"{key[0]}\0{key[1]}".encode()) % len(self.planners)

    def _janitor(self) -> None:
        """Answer queued frames past their deadline (workers may all be busy), evict idle
        sequences, restart dead workers. An error in one round is logged; the next one runs."""
        period = min(1.0, self.options.sequence_idle_timeout_s / 4)
        next_evict = self.clock() + period
        while True:
            try:
                with self._cond:
                    if self._stopping:
                        return
                    now = self.clock()
                    for item in list(self._queue.values()):
                        if now >= item.deadline:
                            self._fail(item, DeadlineExceeded(
                                f"not scheduled within the deadline "
                                f"({item.deadline - item.enqueued:.2f} s)"))
                    self._cond.wait(min(self._next_wait(now), period))
                if self.supervise_workers:
                    self.supervise()
                if self.clock() >= next_evict:
                    self.evict_idle()
                    next_evict = self.clock() + period
            except Exception:  # noqa: BLE001 - the janitor must outlive any one round
                log.exception("sequence janitor round failed")
                time.sleep(0.1)

    def _resolve(self, item: _Item, result: FrameResult, outcome: str) -> None:
        self.metrics.count_frame(outcome)
        try:
            item.future.set_result(result)
        except InvalidStateError:  # the waiter gave up (cancelled)
            pass

    def _fail(self, item: _Item, exc: Exception) -> None:
        """Remove a waiting item and answer it with ``exc`` (lock held)."""
        self._queue.pop(item.id, None)
        self._unpend(item)
        outcome = {409: "stale", 504: "timeout", 503: "rejected", 499: "cancelled"}.get(
            getattr(exc, "status", 500), "error")
        self.metrics.count_frame(outcome)
        try:
            item.future.set_exception(exc)
        except InvalidStateError:
            pass

    def _unpend(self, item: _Item) -> None:
        if item.key is None:
            return
        pending = self._pending.get(item.key)
        if pending and item in pending:
            pending.remove(item)
            if not pending:
                del self._pending[item.key]

    def _eligible(self, item: _Item, instance: int) -> bool:
        if item.instance is not None and item.instance != instance:
            return False
        if item.key is None:
            return True
        return item.key not in self._busy and self._pending[item.key][0] is item

    def _take(self, instance: int, batch: list[_Item], now: float) -> None:
        """Move eligible items into ``batch`` (lock held); answer stale/expired/replays."""
        rescan = True
        while rescan and len(batch) < self.options.max_batch_size:
            rescan = False  # answering an item may make the next frame of its sequence eligible
            for item in list(self._queue.values()):
                if len(batch) >= self.options.max_batch_size:
                    return
                if now >= item.deadline:
                    self._fail(item, DeadlineExceeded(
                        f"not scheduled within the deadline ({item.deadline - item.enqueued:.2f} s)"))
                    rescan = True
                    continue
                if not self._eligible(item, instance):
                    continue
                item.taken = now
                try:
                    if item.key is not None and not self._decide_sequence(item, now):
                        rescan = True
                        continue
                except Exception as exc:  # noqa: BLE001 - this frame fails, the batcher goes on
                    log.error("frame %s: sequence decision failed: %r", item.req.request_id, exc)
                    self._fail(item, exc if isinstance(exc, ServingError) else ServingError(
                        f"internal error while deciding the sequence ({type(exc).__name__})"))
                    rescan = True
                    continue
                del self._queue[item.id]
                self._unpend(item)
                if item.key is not None:
                    self._busy.add(item.key)
                batch.append(item)

    def _decide_sequence(self, item: _Item, now: float) -> bool:
        """Pick the state a sequence frame runs with; False if answered without the model."""
        req = item.req
        ts = int(req.timestamp_us)
        seq = self._sequences.get(item.key)
        if req.sequence_start:
            item.state, item.state_valid = None, False
            return True
        if seq is None:
            item.state, item.state_valid, item.reset_reason = None, False, "unknown_sequence"
            return True
        if ts < seq.last_ts:
            self._fail(item, StaleFrame(
                f"timestamp_us: {ts} is older than the last applied frame ({seq.last_ts}) of "
                f"sequence {req.sequence_id!r}"))
            return False
        if ts == seq.last_ts:  # a retry: the same answer again, the state unchanged
            self._queue.pop(item.id, None)
            self._unpend(item)
            seq.last_used = now
            self._resolve(item, replace(seq.last_result, replayed=True,
                                        queue_ms=(now - item.enqueued) * 1e3, inference_ms=0.0),
                          "replayed")
            return False
        dt = (ts - seq.last_ts) / 1e6
        if dt > self.options.sequence_max_gap_s:
            item.state, item.state_valid, item.reset_reason = None, False, "gap"
            return True
        item.state, item.state_valid, item.dt = seq.state, True, dt
        return True

    def _next_wait(self, now: float) -> float:
        deadlines = [it.deadline for it in self._queue.values()]
        nearest = min(deadlines) - now if deadlines else 0.5
        return max(0.001, min(0.5, nearest))

    def _form_batch(self, instance: int) -> list[_Item] | None:
        opts = self.options
        with self._cond:
            while True:
                batch = self._in_hand[instance]  # the supervisor answers it if the thread dies
                batch.clear()
                now = self.clock()
                self._take(instance, batch, now)
                if batch:
                    break
                if self._stopping and not self._queue:
                    return None
                self._cond.wait(self._next_wait(now))
            close_at = batch[0].enqueued + opts.max_queue_delay_ms / 1e3
            while len(batch) < opts.max_batch_size and not self._stopping:
                remaining = close_at - self.clock()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
                self._take(instance, batch, self.clock())
            return batch

    def _worker(self, instance: int) -> None:
        planner = self.planners[instance]
        try:
            while True:
                try:
                    batch = self._form_batch(instance)
                    if batch is None:
                        return
                    self._run_batch(instance, planner, batch)
                except Exception:  # noqa: BLE001 - never lose an accepted frame, nor the thread
                    log.exception("batch failed")
                    self._answer_in_hand(instance, ServingError("internal error while planning"))
                    time.sleep(0.05)  # a fault that repeats does not spin (deadlines still run)
                finally:
                    self._busy_since[instance] = None
                self._in_hand[instance] = []
        except BaseException:  # the thread dies (the supervisor restarts it): answer its frames
            self._answer_in_hand(instance, ServingError("internal error: the batcher stopped"))
            raise

    def _answer_in_hand(self, instance: int, exc: Exception) -> None:
        with self._cond:
            for item in self._in_hand[instance]:
                self._busy.discard(item.key)
                self._dropped_in_flight.discard(item.key)
                if not item.future.done():
                    self._fail(item, exc)
            self._in_hand[instance] = []
            self._cond.notify_all()

    def _stack(self, batch: list[_Item]):
        inputs = {n: np.stack([np.asarray(it.req.inputs[n], self._specs[n].numpy_dtype)
                               for it in batch]) for n in FRAME_INPUTS}
        inputs["dt"] = np.array([it.dt for it in batch], np.float32)
        states = [it.state if it.state is not None else self._fresh for it in batch]
        state = {n: np.concatenate([s[n] for s in states]) for n in self._fresh}
        state["valid"] = np.array([it.state_valid for it in batch], np.bool_)
        return inputs, state

    def _plan(self, instance: int, planner, batch: list[_Item]):
        inputs, state = self._stack(batch)
        dispatched = self.clock()
        for item in batch:  # queue time = arrival to model call (includes the batching wait)
            item.taken = dispatched
            self.metrics.observe_queue(dispatched - item.enqueued)
        t0 = time.perf_counter()
        self.calls[instance] += 1
        self._busy_since[instance] = dispatched
        try:
            out, new_state = planner.plan(inputs, state)
        finally:
            self._busy_since[instance] = None
        seconds = time.perf_counter() - t0
        self.metrics.observe_batch(instance, len(batch), seconds)
        return out, new_state, seconds

    def _run_batch(self, instance: int, planner, batch: list[_Item]) -> None:
        try:
            groups = [(batch, *self._plan(instance, planner, batch))]
        except Exception as exc:
            if len(batch) == 1:
                self._finish_failed(batch, exc)
                return
            # Isolate the row that broke the batch: every other frame still gets its answer.
            log.warning("batch of %d failed (%s); retrying row by row", len(batch), exc)
            groups = []
            for item in batch:
                try:
                    groups.append(([item], *self._plan(instance, planner, [item])))
                except Exception as row_exc:
                    self._finish_failed([item], row_exc)
        for items, out, new_state, seconds in groups:
            self._commit(instance, items, out, new_state, seconds)

    def _finish_failed(self, items: list[_Item], exc: Exception) -> None:
        if isinstance(exc, ValueError):
            err: Exception = InvalidFrame(str(exc))
        else:
            log.error("planner failed: %r", exc)
            err = ServingError(f"inference failed: {type(exc).__name__}")
        with self._cond:
            for item in items:
                self._busy.discard(item.key)
                self._dropped_in_flight.discard(item.key)
                self._fail(item, err)
            self._cond.notify_all()

    def _commit(self, instance, items, out, new_state, seconds) -> None:
        try:
            if "expert_active" in out:
                self.metrics.count_experts(self.expert_names, out["expert_active"])
        except Exception:  # noqa: BLE001 - a metric never costs an answer
            log.exception("expert metrics failed")
        with self._cond:
            now = self.clock()
            for r, item in enumerate(items):
                key = item.key
                self._busy.discard(key)
                dropped = key in self._dropped_in_flight
                self._dropped_in_flight.discard(key)
                try:
                    self._commit_one(instance, item, r, len(items), out, new_state, seconds,
                                     now, dropped)
                except Exception as exc:  # noqa: BLE001 - this frame fails, the others commit
                    if not isinstance(exc, ServingError):
                        log.error("frame %s: commit failed: %r", item.req.request_id, exc)
                        exc = ServingError(f"internal error while answering the frame "
                                           f"({type(exc).__name__})")
                    self._fail(item, exc)
            self._cond.notify_all()

    def _commit_one(self, instance, item, r, size, out, new_state, seconds, now, dropped):
        key, req = item.key, item.req
        if now > item.deadline:  # too late: the answer is not given, the state not kept
            raise DeadlineExceeded("planning finished after the deadline")
        outputs = {k: v[r].copy() for k, v in out.items()}
        state = ({k: v[r:r + 1].copy() for k, v in new_state.items()}
                 if key is not None and not dropped and not req.sequence_end else None)
        for group, arrays in (("output", outputs), ("state", state or {})):
            for name, a in arrays.items():
                if a.dtype.kind in "fc" and not np.isfinite(a).all():
                    raise UnprocessableResult(
                        f"{name}: the model's {group} for this frame is not finite (NaN or "
                        "infinity); its inputs are outside what the model handles, and its "
                        "sequence state was not updated")
        result = FrameResult(
            outputs=outputs, model_id=self.model_id,
            state_valid=item.state_valid, state_reset=item.reset_reason is not None,
            reset_reason=item.reset_reason, dt_s=item.dt,
            queue_ms=(item.taken - item.enqueued) * 1e3, inference_ms=seconds * 1e3,
            batch_size=size, instance=instance)
        if key is not None and not dropped:
            if req.sequence_end:
                self._sequences.pop(key, None)
            else:
                self._sequences[key] = _Sequence(state=state, last_ts=int(req.timestamp_us),
                                                 last_result=result, last_used=now)
        self._resolve(item, result, "ok")
