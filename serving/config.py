"""Every option of ``prismad serve`` in one table (Triton-style named options).

Each option has a command-line flag (``--max-batch-size``) and an environment variable
(``PRISMAD_MAX_BATCH_SIZE``); the flag wins over the environment, the environment over the
default. :func:`options_table` renders the table for the README and ``--help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from dataclasses import dataclass, field

from prismad.devices import available_cpus

ENV_PREFIX = "PRISMAD_"


def _opt(default, help: str, choices=None):
    return field(default=default, metadata={"help": help, "choices": choices})


@dataclass
class ServingConfig:
    # -- model -------------------------------------------------------------------------
    model: str = _opt("", "checkpoint directory (torch) or .onnx file (onnx)")
    backend: str = _opt("auto", "onnx, torch, or auto (onnx for a .onnx file or a directory "
                        "holding model.onnx, else torch)", ("auto", "onnx", "torch"))
    device: str = _opt("auto", "torch backend: cpu, cuda or cuda:N (auto: cuda when available)")
    compile: bool = _opt(False, "torch backend: run the model through torch.compile (compiled "
                         "at the warm-up batch sizes)")
    providers: str = _opt("auto", "onnx backend: comma list of ONNX Runtime execution providers "
                          "(cpu, cuda, tensorrt or full names); auto: cuda when this onnxruntime "
                          "has it, else cpu; an unavailable one is logged and skipped; "
                          "/v1/model names the one that runs")
    instances: int = _opt(1, "model instances, each with its own batcher worker; sequences "
                          "are pinned to an instance by id")
    threads: int = _opt(0, "thread budget shared by the model instances and the decode pool "
                        "(0: the machine's cores)")
    decode_workers: int = _opt(0, "frames decoded at once (0: a quarter of the budget, 1..8); "
                               "each frame's images decode in parallel on every core")
    fast_decode: bool = _opt(True, "JPEG decoding at 1/2, 1/4 or 1/8 size when the image is "
                             "at least that much wider than the model input")
    # -- network -----------------------------------------------------------------------
    host: str = _opt("127.0.0.1", "bind address (loopback by default)")
    port: int = _opt(8000, "TCP port")
    api_key_file: str = _opt("", "file of API keys, one per line (`name:key` or `key`); "
                             "empty: no authentication")
    # -- dynamic batching --------------------------------------------------------------
    max_batch_size: int = _opt(8, "most frames in one model call")
    max_queue_delay_ms: float = _opt(5.0, "longest wait for more frames after the first "
                                     "frame of a batch was queued")
    max_decode_wait_ms: float = _opt(100.0, "longest a batch stays open, from its first "
                                     "frame's queueing, for frames it sees being decoded "
                                     "(with none decoding and none queued a frame runs at "
                                     "once)")
    max_queue_size: int = _opt(64, "frames waiting for a batch; beyond it requests get 503 "
                               "with Retry-After")
    request_timeout_s: float = _opt(30.0, "deadline of a frame from arrival (504 after it; "
                                    "a frame may ask for less with timeout_ms)")
    # -- sequences ---------------------------------------------------------------------
    sequence_idle_timeout_s: float = _opt(60.0, "a sequence without frames for this long "
                                          "is evicted")
    sequence_max_gap_s: float = _opt(5.0, "a frame further than this from its sequence's "
                                     "previous frame restarts the sequence (state_reset)")
    max_sequences_per_key: int = _opt(1024, "live sequences per API key (429 beyond)")
    state_store: str = _opt("memory", "where sequence state lives: memory (this process) or "
                            "redis://host:port/db, shared by every replica (state tensors, last "
                            "timestamp, owner, last answer, model version; idle sequences "
                            "expire by TTL = --sequence-idle-timeout-s)")
    state_store_prefix: str = _opt("prismad:", "key prefix in the shared state store (one per "
                                   "deployment sharing a Redis)")
    # -- limits ------------------------------------------------------------------------
    max_frame_body_mb: float = _opt(32.0, "body limit of POST /v1/plan (413 beyond)")
    max_batch_body_mb: float = _opt(256.0, "body limit of POST /v1/plan/batch")
    max_frames_per_request: int = _opt(64, "frames in one POST /v1/plan/batch")
    max_image_mb: float = _opt(48.0, "decoded size of one camera image, from its header "
                               "before decoding (413 beyond)")
    max_frame_decoded_mb: float = _opt(160.0, "decoded size of one frame's images together "
                                       "(413 beyond)")
    max_decoded_mb_in_flight: float = _opt(512.0, "decoded image bytes in flight, server-wide "
                                           "(503 with Retry-After beyond)")
    max_requests_in_flight: int = _opt(0, "inference requests admitted at once, counted from "
                                       "the moment the body is read (decode, queue and "
                                       "inference included); beyond, 503 with Retry-After "
                                       "(0: max-queue-size + max-batch-size x instances)")
    # -- connections -------------------------------------------------------------------
    header_timeout_s: float = _opt(10.0, "a connection must send a request's complete headers "
                                   "within this time (from its opening or its previous "
                                   "response); closed with 408 otherwise (idle connections too)")
    body_timeout_s: float = _opt(60.0, "a request's body must arrive in full within this time "
                                 "after its headers (408 and closed otherwise)")
    keep_alive_timeout_s: float = _opt(5.0, "an idle keep-alive connection is closed after "
                                       "this time")
    max_connections: int = _opt(1024, "concurrent connections and requests (uvicorn's "
                                "limit_concurrency); beyond, 503")
    # -- Ray Serve (prismad serve --ray; needs the 'ray' extra) --------------------------
    ray: bool = _opt(False, "serve on Ray Serve: replicas of this server (each with its own "
                     "engine) behind Ray's HTTP proxy on --host/--port; use a shared "
                     "--state-store redis://... with more than one replica")
    ray_address: str = _opt("", "Ray cluster to join (empty: start a local one)")
    ray_num_replicas: int = _opt(1, "fixed replica count (ignored when --ray-max-replicas is "
                                 "set)")
    ray_min_replicas: int = _opt(1, "autoscaling: fewest replicas")
    ray_max_replicas: int = _opt(0, "autoscaling: most replicas (0: no autoscaling, "
                                 "--ray-num-replicas fixed)")
    ray_target_ongoing_requests: float = _opt(8.0, "autoscaling: requests in flight per "
                                              "replica the autoscaler aims for")
    ray_max_ongoing_requests: int = _opt(64, "requests one replica takes at once (the proxy "
                                         "queues the rest)")
    ray_replica_cpus: float = _opt(1.0, "CPUs Ray reserves per replica")
    ray_batching: str = _opt("engine", "engine: the engine's dynamic batcher in each replica; "
                             "serve: Ray Serve's @serve.batch gathers the frames and the engine "
                             "runs them at once", ("engine", "serve"))
    # -- operations --------------------------------------------------------------------
    warmup: bool = _opt(True, "run the model at batch 1 and max-batch-size before /readyz "
                        "turns ready")
    graceful_shutdown_s: float = _opt(30.0, "on SIGTERM, time in-flight requests get to finish")
    viewer: bool = _opt(True, "GET /viewer, the live viewer page, and POST /v1/demo/frames, "
                        "its synthetic scenes (behind the API keys like /v1)")
    log_level: str = _opt("info", "debug, info, warning or error",
                          ("debug", "info", "warning", "error"))

    def validate(self) -> "ServingConfig":
        positive = ["instances", "port", "max_batch_size", "max_queue_size",
                    "max_sequences_per_key", "max_frames_per_request", "max_connections"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{flag(name)} must be at least 1, got {getattr(self, name)}")
        for name in ["max_queue_delay_ms", "max_decode_wait_ms", "threads", "decode_workers",
                     "max_requests_in_flight"]:
            if getattr(self, name) < 0:
                raise ValueError(f"{flag(name)} must not be negative")
        for name in ["request_timeout_s", "sequence_idle_timeout_s", "sequence_max_gap_s",
                     "max_frame_body_mb", "max_batch_body_mb", "max_image_mb",
                     "max_frame_decoded_mb", "max_decoded_mb_in_flight", "header_timeout_s",
                     "body_timeout_s", "keep_alive_timeout_s", "graceful_shutdown_s"]:
            if not getattr(self, name) > 0:
                raise ValueError(f"{flag(name)} must be positive")
        store = self.state_store.strip()
        if store != "memory" and not store.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"{flag('state_store')} must be 'memory' or a redis:// URL, "
                             f"got {self.state_store!r}")
        for name in ["ray_num_replicas", "ray_min_replicas", "ray_max_ongoing_requests"]:
            if getattr(self, name) < 1:
                raise ValueError(f"{flag(name)} must be at least 1, got {getattr(self, name)}")
        if self.ray_max_replicas and self.ray_max_replicas < self.ray_min_replicas:
            raise ValueError(f"{flag('ray_max_replicas')} must be 0 or at least "
                             f"{flag('ray_min_replicas')}")
        if not (self.ray_target_ongoing_requests > 0 and self.ray_replica_cpus >= 0):
            raise ValueError(f"{flag('ray_target_ongoing_requests')} must be positive and "
                             f"{flag('ray_replica_cpus')} not negative")
        if self.max_frame_decoded_mb > self.max_decoded_mb_in_flight:
            raise ValueError(f"{flag('max_frame_decoded_mb')} must not exceed "
                             f"{flag('max_decoded_mb_in_flight')} (a frame could never decode)")
        for f in dataclasses.fields(self):
            choices = f.metadata.get("choices")
            if choices and getattr(self, f.name) not in choices:
                raise ValueError(f"{flag(f.name)} must be one of {', '.join(choices)}")
        return self

    # -- derived -----------------------------------------------------------------------
    def resolved_backend(self) -> str:
        from export.planners import backend_of

        return backend_of(self.model, self.backend)

    def requests_in_flight_limit(self) -> int:
        return self.max_requests_in_flight or (self.max_queue_size
                                               + self.max_batch_size * self.instances)

    def thread_budget(self) -> dict:
        """How the cores are split: decode pool + per-instance model threads. A frame's images
        decode in parallel on every core (serving.frames.image_pool) and the model gets the
        whole budget too: the OS gives the cores to whichever has work (decode when decoding
        is the queue, the model when nothing decodes), instead of a fixed split that leaves
        one idle."""
        total = self.threads or available_cpus()
        decode = self.decode_workers or min(8, max(1, total // 4))
        per_instance = max(1, total // self.instances)
        return {"total": total, "decode_workers": decode, "instances": self.instances,
                "threads_per_instance": per_instance}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def env_name(name: str) -> str:
    return ENV_PREFIX + name.upper()


def _parse(f: dataclasses.Field, text: str):
    kind = type(f.default)
    if kind is bool:
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{env_name(f.name)}: expected true/false, got {text!r}")
    try:
        return kind(text)
    except ValueError:
        raise ValueError(f"{env_name(f.name)}: expected {kind.__name__}, got {text!r}") from None


def from_env(environ=None, **overrides) -> ServingConfig:
    """Defaults, then ``PRISMAD_*`` variables, then ``overrides`` (not None)."""
    environ = os.environ if environ is None else environ
    values = {}
    for f in dataclasses.fields(ServingConfig):
        if env_name(f.name) in environ:
            values[f.name] = _parse(f, environ[env_name(f.name)])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return ServingConfig(**values).validate()


def add_arguments(parser) -> None:
    """One flag per option; defaults come from the environment at parse time (None here)."""
    for f in dataclasses.fields(ServingConfig):
        help_text = f"{f.metadata['help']} [env {env_name(f.name)}, default {f.default!r}]"
        if isinstance(f.default, bool):
            parser.add_argument(flag(f.name), dest=f.name, default=None,
                                action=argparse.BooleanOptionalAction, help=help_text)
        else:
            parser.add_argument(flag(f.name), dest=f.name, default=None, type=type(f.default),
                                choices=f.metadata.get("choices"), help=help_text)


def from_args(args, environ=None) -> ServingConfig:
    names = [f.name for f in dataclasses.fields(ServingConfig)]
    return from_env(environ, **{n: getattr(args, n, None) for n in names})


def options_table() -> str:
    """Markdown table of every option (README)."""
    rows = ["| flag | environment | default | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(ServingConfig):
        rows.append(f"| `{flag(f.name)}` | `{env_name(f.name)}` | `{f.default!r}` | "
                    f"{f.metadata['help']} |")
    return "\n".join(rows)
