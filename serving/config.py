"""Every option of ``prismad serve`` in one table (Triton-style named options).

Each option has a command-line flag (``--max-batch-size``) and an environment variable
(``PRISMAD_MAX_BATCH_SIZE``); the flag wins over the environment, the environment over the
default. :class:`ServingConfig` is a pydantic-settings model: it reads the ``PRISMAD_*``
variables itself, parses and bounds every value, and :func:`from_env` turns its validation
errors into one line naming the flag and the variable. :func:`options_table` renders the table
for the README and ``--help``.
"""

from __future__ import annotations

from contextvars import ContextVar
from typing import Any, Literal, Mapping, get_args, get_origin

from pydantic import Field, ValidationError, model_validator
from pydantic_settings import BaseSettings, InitSettingsSource, SettingsConfigDict

from prismad.devices import available_cpus

ENV_PREFIX = "PRISMAD_"
# an explicit environment for from_env(environ=...) (tests, ``serve run``); None: os.environ
_ENVIRON: ContextVar[Mapping[str, str] | None] = ContextVar("prismad_environ", default=None)


def _opt(default, help: str, **bounds):
    return Field(default, description=help, **bounds)


class ServingConfig(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid")

    # -- model -------------------------------------------------------------------------
    model: str = _opt("", "checkpoint directory (torch) or .onnx file (onnx)")
    backend: Literal["auto", "onnx", "torch"] = _opt(
        "auto", "onnx, torch, or auto (onnx for a .onnx file or a directory holding model.onnx, "
        "else torch)")
    device: str = _opt("auto", "torch backend: cpu, cuda or cuda:N (auto: cuda when available)")
    compile: bool = _opt(False, "torch backend: run the model through torch.compile (compiled "
                         "at the warm-up batch sizes)")
    collision_check: bool = _opt(False, "torch backend: the inference-time collision-aware plan "
                                 "check on (docs/ARCHITECTURE.md, \"Collision-aware plan check\"); "
                                 "an ONNX graph has it from its export (prismad export "
                                 "--collision-check)")
    providers: str = _opt("auto", "onnx backend: comma list of ONNX Runtime execution providers "
                          "(cpu, cuda, tensorrt or full names); auto: cuda when this onnxruntime "
                          "has it, else cpu; an unavailable one is logged and skipped; "
                          "/v1/model names the one that runs")
    instances: int = _opt(0, "model instances, each with its own batcher worker; sequences "
                          "are pinned to an instance by id (0: 2 for the onnx backend on the "
                          "CPU with a budget of 2 or more threads, else 1)", ge=0)
    threads: int = _opt(0, "thread budget shared by the model instances and the decode pool "
                        "(0: the machine's cores)", ge=0)
    decode_workers: int = _opt(0, "frames decoded at once (0: a quarter of the budget, 2..8); "
                               "each frame's images decode in parallel on every core", ge=0)
    fast_decode: bool = _opt(True, "JPEG decoding at 1/2, 1/4 or 1/8 size when the image is "
                             "at least that much wider than the model input")
    # -- network -----------------------------------------------------------------------
    host: str = _opt("127.0.0.1", "bind address (loopback by default)")
    port: int = _opt(8000, "TCP port", ge=1)
    api_key_file: str = _opt("", "file of API keys, one per line (`name:key` or `key`); "
                             "empty: no authentication")
    # -- dynamic batching --------------------------------------------------------------
    max_batch_size: int = _opt(8, "most frames in one model call", ge=1)
    max_queue_delay_ms: float = _opt(5.0, "longest wait for more frames after the first "
                                     "frame of a batch was queued", ge=0)
    max_decode_wait_ms: float = _opt(100.0, "longest a batch stays open, from its first "
                                     "frame's queueing, for frames it sees being decoded "
                                     "(with none decoding and none queued a frame runs at "
                                     "once)", ge=0)
    max_queue_size: int = _opt(64, "frames waiting for a batch; beyond it requests get 503 "
                               "with Retry-After", ge=1)
    request_timeout_s: float = _opt(30.0, "deadline of a frame from arrival (504 after it; "
                                    "a frame may ask for less with timeout_ms)", gt=0)
    # -- sequences ---------------------------------------------------------------------
    sequence_idle_timeout_s: float = _opt(60.0, "a sequence without frames for this long "
                                          "is evicted", gt=0)
    sequence_max_gap_s: float = _opt(5.0, "a frame further than this from its sequence's "
                                     "previous frame restarts the sequence (state_reset)", gt=0)
    max_sequences_per_key: int = _opt(1024, "live sequences per API key (429 beyond)", ge=1)
    state_store: str = _opt("memory", "where sequence state lives: memory (this process) or "
                            "redis://host:port/db, shared by every replica (state tensors, last "
                            "timestamp, owner, last answer, model version; idle sequences "
                            "expire by TTL = --sequence-idle-timeout-s)")
    state_store_prefix: str = _opt("prismad:", "key prefix in the shared state store (one per "
                                   "deployment sharing a Redis)")
    # -- limits ------------------------------------------------------------------------
    max_frame_body_mb: float = _opt(32.0, "body limit of POST /v1/plan (413 beyond)", gt=0)
    max_batch_body_mb: float = _opt(256.0, "body limit of POST /v1/plan/batch", gt=0)
    max_frames_per_request: int = _opt(64, "frames in one POST /v1/plan/batch", ge=1)
    max_image_mb: float = _opt(48.0, "decoded size of one camera image, from its header "
                               "before decoding (413 beyond)", gt=0)
    max_frame_decoded_mb: float = _opt(160.0, "decoded size of one frame's images together "
                                       "(413 beyond)", gt=0)
    max_decoded_mb_in_flight: float = _opt(512.0, "decoded image bytes in flight, server-wide "
                                           "(503 with Retry-After beyond)", gt=0)
    max_requests_in_flight: int = _opt(0, "inference requests admitted at once, counted from "
                                       "the moment the body is read (decode, queue and "
                                       "inference included); beyond, 503 with Retry-After "
                                       "(0: max-queue-size + max-batch-size x instances)", ge=0)
    # -- connections -------------------------------------------------------------------
    header_timeout_s: float = _opt(10.0, "a connection must send a request's complete headers "
                                   "within this time (from its opening or its previous "
                                   "response); closed with 408 otherwise (idle connections too)",
                                   gt=0)
    body_timeout_s: float = _opt(60.0, "a request's body must arrive in full within this time "
                                 "after its headers (408 and closed otherwise)", gt=0)
    keep_alive_timeout_s: float = _opt(5.0, "an idle keep-alive connection is closed after "
                                       "this time", gt=0)
    max_connections: int = _opt(1024, "concurrent connections and requests (uvicorn's "
                                "limit_concurrency); beyond, 503", ge=1)
    # -- Ray Serve (prismad serve --ray; needs the 'ray' extra) --------------------------
    ray: bool = _opt(False, "serve on Ray Serve: replicas of this server (each with its own "
                     "engine) behind Ray's HTTP proxy on --host/--port; use a shared "
                     "--state-store redis://... with more than one replica")
    ray_address: str = _opt("", "Ray cluster to join (empty: start a local one)")
    ray_num_replicas: int = _opt(1, "fixed replica count (ignored when --ray-max-replicas is "
                                 "set)", ge=1)
    ray_min_replicas: int = _opt(1, "autoscaling: fewest replicas", ge=1)
    ray_max_replicas: int = _opt(0, "autoscaling: most replicas (0: no autoscaling, "
                                 "--ray-num-replicas fixed)", ge=0)
    ray_target_ongoing_requests: float = _opt(8.0, "autoscaling: requests in flight per "
                                              "replica the autoscaler aims for", gt=0)
    ray_max_ongoing_requests: int = _opt(64, "requests one replica takes at once (the proxy "
                                         "queues the rest)", ge=1)
    ray_replica_cpus: float = _opt(1.0, "CPUs Ray reserves per replica", ge=0)
    ray_batching: Literal["engine", "serve"] = _opt(
        "engine", "engine: the engine's dynamic batcher in each replica; serve: Ray Serve's "
        "@serve.batch gathers the frames and the engine runs them at once")
    # -- operations --------------------------------------------------------------------
    warmup: bool = _opt(True, "run the model at batch 1 and max-batch-size before /readyz "
                        "turns ready")
    graceful_shutdown_s: float = _opt(30.0, "on SIGTERM, time in-flight requests get to "
                                      "finish", gt=0)
    viewer: bool = _opt(True, "GET /viewer, the live viewer page, and POST /v1/demo/frames, "
                        "its synthetic scenes (behind the API keys like /v1)")
    log_level: Literal["debug", "info", "warning", "error"] = _opt(
        "info", "debug, info, warning or error")

    @model_validator(mode="after")
    def _consistent(self) -> "ServingConfig":
        store = self.state_store.strip()
        if store != "memory" and not store.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"{flag('state_store')} must be 'memory' or a redis:// URL, "
                             f"got {self.state_store!r}")
        if self.ray_max_replicas and self.ray_max_replicas < self.ray_min_replicas:
            raise ValueError(f"{flag('ray_max_replicas')} must be 0 or at least "
                             f"{flag('ray_min_replicas')}")
        if self.max_frame_decoded_mb > self.max_decoded_mb_in_flight:
            raise ValueError(f"{flag('max_frame_decoded_mb')} must not exceed "
                             f"{flag('max_decoded_mb_in_flight')} (a frame could never decode)")
        return self

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings,
                                   dotenv_settings, file_secret_settings):
        """Keyword arguments over the environment over the defaults (no .env or secrets
        files); the environment is :func:`from_env`'s mapping when it was given one."""
        environ = _ENVIRON.get()
        if environ is not None:
            env_settings = InitSettingsSource(settings_cls, {
                name: environ[env_name(name)] for name in settings_cls.model_fields
                if env_name(name) in environ})
        return init_settings, env_settings

    # -- derived -----------------------------------------------------------------------
    def resolved_backend(self) -> str:
        from export.planners import backend_of

        return backend_of(self.model, self.backend)

    def requests_in_flight_limit(self) -> int:
        return self.max_requests_in_flight or (self.max_queue_size
                                               + self.max_batch_size * self.resolved_instances())

    def resolved_instances(self) -> int:
        """``instances``, or for 0: 2 when the onnx backend runs on the CPU with a budget of
        at least 2 threads (each instance then has half of them), else 1.

        Measured on 2 cores (tiny, six 1600x900 JPEGs per frame, alternating runs): two
        1-thread instances and 2 decode workers delivered 30.7 / 38.1 frames/s at 16 clients
        against one 2-thread instance's 24.4 / 29.7 (a frame's run no longer waits for a
        second intra-op thread that a decode holds), 4-7 % less at one client."""
        if self.instances:
            return self.instances
        if (self.threads or available_cpus()) < 2 or self.resolved_backend() != "onnx":
            return 1
        try:
            from export.ort_planner import choose_providers
            first = choose_providers(self.providers, warn=False)[0]
        except ImportError:  # no onnxruntime: loading fails later, with its own message
            return 1
        return 2 if first == "CPUExecutionProvider" else 1

    def thread_budget(self) -> dict:
        """How the cores are split: decode pool + per-instance model threads. A frame's images
        decode in parallel on every core (serving.frames.image_pool) and the model instances
        share the budget: the OS gives the cores to whichever has work (decode when decoding
        is the queue, the model when nothing decodes), instead of a fixed split that leaves
        one idle. At least 2 decode workers, so that a frame decodes while another's images
        are being resized."""
        total = self.threads or available_cpus()
        instances = self.resolved_instances()
        decode = self.decode_workers or min(8, max(2, total // 4))
        per_instance = max(1, total // instances)
        return {"total": total, "decode_workers": decode, "instances": instances,
                "threads_per_instance": per_instance}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def env_name(name: str) -> str:
    return ENV_PREFIX + name.upper()


def _one_line(exc: ValidationError) -> str:
    """The first error of ``exc`` as '--flag (PRISMAD_FLAG): what, got value'."""
    err = exc.errors(include_url=False)[0]
    msg = err["msg"].removeprefix("Value error, ")
    if not err["loc"]:  # a cross-field rule: its message names the flags
        return msg
    name = str(err["loc"][0])
    if err["type"] == "extra_forbidden":
        return f"{name}: not a prismad serve option"
    return f"{flag(name)} ({env_name(name)}): {msg[0].lower()}{msg[1:]}, got {err['input']!r}"


def from_env(environ: Mapping[str, str] | None = None, **overrides) -> ServingConfig:
    """Defaults, then ``PRISMAD_*`` variables (of ``environ``, else the process's), then
    ``overrides`` (not None). Errors: ValueError, one line naming the flag and variable."""
    token = _ENVIRON.set(environ)
    try:
        return ServingConfig(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        raise ValueError(_one_line(exc)) from None
    finally:
        _ENVIRON.reset(token)


def _argparse_type(annotation) -> Any:
    return annotation if annotation in (int, float) else str


def _choices(annotation) -> tuple | None:
    return get_args(annotation) if get_origin(annotation) is Literal else None


def add_arguments(parser) -> None:
    """One flag per option; defaults come from the environment at parse time (None here)."""
    import argparse

    for name, f in ServingConfig.model_fields.items():
        help_text = f"{f.description} [env {env_name(name)}, default {f.default!r}]"
        if isinstance(f.default, bool):
            parser.add_argument(flag(name), dest=name, default=None,
                                action=argparse.BooleanOptionalAction, help=help_text)
        else:
            parser.add_argument(flag(name), dest=name, default=None,
                                type=_argparse_type(f.annotation),
                                choices=_choices(f.annotation), help=help_text)


def from_args(args, environ=None) -> ServingConfig:
    return from_env(environ, **{n: getattr(args, n, None) for n in ServingConfig.model_fields})


def options_table() -> str:
    """Markdown table of every option (README)."""
    rows = ["| flag | environment | default | meaning |", "|---|---|---|---|"]
    for name, f in ServingConfig.model_fields.items():
        rows.append(f"| `{flag(name)}` | `{env_name(name)}` | `{f.default!r}` | "
                    f"{f.description} |")
    return "\n".join(rows)
