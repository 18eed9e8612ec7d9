"""``prismad bench fps|http|preprocess|faults|soak|state|scale|gemm``: the benchmarks on the command line."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _write(path, text: str) -> None:
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def _emit(args, report: dict, text: str) -> None:
    """A benchmark's Markdown on stdout, its report to --json and the Markdown to --markdown."""
    from prismad.errors import write_json

    print(text)
    write_json(args.json, report)
    _write(args.markdown, text if text.endswith("\n") else text + "\n")


def _fps(args) -> int:
    from benchmarks.common import parse_choice_list, parse_int_list
    from benchmarks.fps import EXECUTIONS, fps_markdown, fps_plot, parse_backends, rederive, run_fps

    if args.from_json:  # re-render a saved report (figures recomputed from its raw calls)
        report = rederive(json.loads(Path(args.from_json).read_text()))
    else:
        report = run_fps(
            config=args.config, checkpoint=args.checkpoint,
            backends=tuple(parse_backends(args.backend)),
            executions=tuple(parse_choice_list(args.execution, "--execution", EXECUTIONS)),
            top_ks=tuple(parse_int_list(args.top_k, "--top-k", 1, 3)),
            batch_sizes=tuple(parse_int_list(args.batch_sizes, "--batch-sizes", 1, 4096)),
            iters=args.iters, warmup=args.warmup, block=args.block,
            threads=args.threads or None, device=args.device, precision=args.precision,
            parts=tuple(parse_choice_list(args.parts, "--parts", ("model", "head"))),
            profile=args.profile, frames=args.frames, scenes=args.scenes, workdir=args.workdir,
            note=args.note, max_seconds=args.max_seconds, log=_log)
    _emit(args, report, fps_markdown(report))
    if args.plot:
        fps_plot(report, args.plot)
    return 0


def _http(args) -> int:
    from benchmarks.common import parse_int_list
    from benchmarks.http_load import http_markdown, run_http

    report = run_http(
        url=args.url, serve=args.serve, model=args.model, backend=args.backend,
        concurrency=tuple(parse_int_list(args.concurrency, "--concurrency", 1, 4096)),
        duration_s=args.duration_s, max_requests=args.max_requests, sequences=args.sequences,
        frames=args.frames, height=args.height, width=args.width, quality=args.quality,
        top_k=args.top_k, warmup_requests=args.warmup_requests,
        server_threads=args.server_threads, max_batch_size=args.max_batch_size,
        max_queue_delay_ms=args.max_queue_delay_ms, direct_threads=args.direct_threads,
        direct_iters=args.direct_iters, timeout_s=args.timeout_s, note=args.note,
        peers=[p.strip() for p in (args.peer or "").split(",") if p.strip()],
        with_full_decode=args.with_full_decode, stateless=args.stateless,
        check_frames=args.check_frames, serve_args=shlex.split(args.serve_args or ""),
        interleave=args.interleave, log=_log)
    text = http_markdown(report)
    _emit(args, report, text)
    return 0


def _preprocess(args) -> int:
    from benchmarks.preprocess import DECODERS, preprocess_markdown, run_preprocess
    from benchmarks.common import parse_choice_list
    from prismad.config import get_config

    configs = [c.strip() for c in args.config.split(",") if c.strip()]
    for c in configs:
        get_config(c)  # an unknown name is a one-line error
    decoders = parse_choice_list(args.decoders, "--decoders", DECODERS) if args.decoders else None
    report = run_preprocess(configs, iters=args.iters, warmup=args.warmup, quality=args.quality,
                            height=args.height, width=args.width, decoders=decoders,
                            shift_checkpoint=args.shift_checkpoint if args.shift_frames else None,
                            shift_frames=args.shift_frames, log=_log)
    text = preprocess_markdown(report)
    _emit(args, report, text)
    return 0


def _served_model(args) -> tuple[str, str]:
    """--serve MODEL, else a seeded random initialisation of --config saved under --workdir;
    and where its weights come from."""
    if args.serve is not None:
        return args.serve, "given"
    from benchmarks.common import resolve_checkpoint

    path, _, source = resolve_checkpoint(args.config, None, Path(args.workdir))
    return str(path), source


def _faults(args) -> int:
    from benchmarks.faults import faults_markdown, run_faults

    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    model, source = _served_model(args)
    report = run_faults(model, args.backend, cases or None, log=_log)
    report["weights"] = source
    text = faults_markdown(report)
    _emit(args, report, text)
    return 0


def _soak(args) -> int:
    from benchmarks.soak import run_soak, soak_markdown

    model, source = _served_model(args)
    report = run_soak(
        model, args.backend, duration_s=args.duration_s, rate=args.rate, fraction=args.fraction,
        capacity_s=args.capacity_s, capacity_concurrency=args.capacity_concurrency,
        lanes=args.lanes, stateless_share=args.stateless_share, sequences=args.sequences,
        frames=args.frames, height=args.height, width=args.width, quality=args.quality,
        top_k=args.top_k, sample_s=args.sample_s, warmup_fraction=args.warmup_fraction,
        sigterm=args.sigterm, sigterm_in_flight=args.sigterm_in_flight,
        server_threads=args.server_threads, max_batch_size=args.max_batch_size,
        max_queue_delay_ms=args.max_queue_delay_ms, timeout_s=args.timeout_s, note=args.note,
        log=_log)
    report["weights"] = source
    text = soak_markdown(report)
    _emit(args, report, text)
    return 0


def _precision(args) -> int:
    from benchmarks.precision import precision_markdown, run_precision

    precisions = [p.strip() for p in args.precisions.split(",") if p.strip()]
    bad = [p for p in precisions if p not in ("fp32", "fp16", "int8")]
    if bad:
        raise ValueError(f"--precisions: {bad[0]!r} is not one of fp32, fp16, int8")
    report = run_precision(args.checkpoint, precisions, split=args.split, num_scenes=args.num_scenes,
                           threads=args.threads or 1, iters=args.iters, warmup=args.warmup,
                           speed_config=args.speed_config, workdir=args.workdir,
                           calibration_frames=args.calibration_frames, note=args.note, log=_log)
    text = precision_markdown(report)
    _emit(args, report, text)
    return 0


def _gemm(args) -> int:
    from benchmarks.common import gemm_peak
    from prismad.devices import available_cpus
    from prismad.errors import write_json

    sizes = tuple(int(s) for s in args.sizes.split(",") if s.strip())
    report = gemm_peak(args.threads or available_cpus(), args.device, args.dtype, sizes)
    print(json.dumps(report, indent=2))
    write_json(args.json, report)
    return 0


def _state(args) -> int:
    from benchmarks.common import parse_choice_list
    from benchmarks.state_store import run_state, state_markdown

    report = run_state(configs=tuple(parse_choice_list(args.configs, "--configs",
                                                       ("xs", "tiny", "paper"))),
                       iters=args.iters, engine_config=args.engine_config or None,
                       engine_frames=args.engine_frames, threads=args.threads,
                       redis_url=args.redis_url, note=args.note, log=_log)
    text = state_markdown(report)
    _emit(args, report, text)
    return 0


def _scale(args) -> int:
    from benchmarks.common import parse_choice_list, parse_int_list
    from benchmarks.ray_scale import run_scale, scale_markdown

    report = run_scale(model=args.model, config=args.config, backend=args.backend,
                       replicas=tuple(parse_int_list(args.replicas, "--replicas", 1, 64)),
                       batching=tuple(parse_choice_list(args.batching, "--batching",
                                                        ("engine", "serve"))),
                       concurrency=args.concurrency, duration_s=args.duration_s,
                       height=args.height, width=args.width, replica_cpus=args.replica_cpus,
                       threads=args.threads, redis_url=args.redis_url, note=args.note, log=_log)
    text = scale_markdown(report)
    _emit(args, report, text)
    return 0


def _report_options(p, func, note: bool = True, markdown: bool = True) -> None:
    """The report flags every benchmark takes (--note, --json, --markdown), and its runner."""
    if note:
        p.add_argument("--note", default=None, help="free text stored in the report (e.g. "
                       "what else ran on the machine)")
    p.add_argument("--json", metavar="PATH", help="write the report as JSON")
    if markdown:
        p.add_argument("--markdown", metavar="PATH", help="write the report's Markdown table")
    p.set_defaults(func=func)


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: FPS per top-K, HTTP load, preprocessing",
                       description="Benchmarks of PrismAD on this machine. Each writes a JSON "
                       "report (--json) with the date and the machine, and prints a Markdown "
                       "table.")
    bench = p.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    bench.required = True

    f = bench.add_parser(
        "fps", help="frames per second per backend, execution mode, top-K and batch size",
        description="Frames per second of the full model and of the planning head alone, per "
                    "(backend torch|onnx, execution sparse|dense, top-K, batch size), on rendered "
                    "frames with the temporal state threaded; parameters and FLOPs counted per "
                    "frame for the experts actually executed; achieved GFLOP/s against the "
                    "machine's measured GEMM peak; the sparse-execution efficiency "
                    "((t3 - t1)/t3) / ((F3 - F1)/F3); the top operators of one forward.")
    f.add_argument("--config", default=None, help="preset (tiny, paper, xs) or config .json "
                   "(default: the checkpoint's, else tiny)")
    f.add_argument("--checkpoint", metavar="PATH", help="checkpoint directory (default: a "
                   "seeded random initialisation of --config, saved under --workdir)")
    f.add_argument("--backend", default="torch,onnx",
                   help="comma list of torch, onnx, each with optional variants: torch:reference "
                   "(the reference deformable aggregation: a row of the speed-up), torch:compile "
                   "(torch.compile), onnx:reference, onnx:fp16, onnx:int8 (prismad export "
                   "--precision), onnx:cuda, onnx:tensorrt (execution providers)")
    f.add_argument("--execution", default="sparse,dense", help="comma list of sparse, dense")
    f.add_argument("--top-k", default="1,2,3", help="comma list of 1, 2, 3")
    f.add_argument("--batch-sizes", default="1,8", help="comma list of batch sizes")
    f.add_argument("--iters", type=int, default=30, help="timed calls per row")
    f.add_argument("--warmup", type=int, default=3, help="untimed calls per row first")
    f.add_argument("--block", type=int, default=5, help="consecutive calls per row per round "
                   "(rows are interleaved round by round)")
    f.add_argument("--frames", type=int, default=8, help="rendered frames per sequence lane")
    f.add_argument("--scenes", type=int, default=None, help="scenes rendered (default: one per "
                   "lane, lanes = the largest batch size)")
    f.add_argument("--threads", type=int, default=0, help="threads (0: the CPUs available)")
    f.add_argument("--device", default="auto", help="cpu or cuda[:N] (default: cuda when "
                   "available); on cuda the onnx rows ask for the CUDA execution provider")
    f.add_argument("--precision", default="fp32", choices=("fp32", "fp16", "bf16"),
                   help="autocast precision on CUDA")
    f.add_argument("--parts", default="model,head", help="comma list: model (the full model) "
                   "and/or head (the planning head alone, perception outputs cached)")
    f.add_argument("--no-profile", dest="profile", action="store_false",
                   help="skip the torch.profiler top-operator profile")
    f.add_argument("--max-seconds", type=float, default=None,
                   help="stop the timed rounds of one batch size after this long")
    f.add_argument("--workdir", default="runs/bench", help="exports, caches, random checkpoints")
    f.add_argument("--from-json", metavar="PATH", help="measure nothing: re-render a saved "
                   "report (Markdown, plot, JSON) from its raw calls")
    f.add_argument("--plot", metavar="PATH", help="write a PNG plot of FPS vs top-K")
    _report_options(f, _fps)

    h = bench.add_parser(
        "http", help="the HTTP service under load, against the planner called directly",
        description="Async HTTP load generator (loopback only) posting multipart JPEG frames of "
                    "several sequences to POST /v1/plan at each concurrency level, bounded in "
                    "time and request count: throughput, latency p50/p95/p99, statuses, the batch "
                    "sizes the server formed; then the planner called directly at those batch "
                    "sizes, so the service's overhead is a ratio.")
    target = h.add_mutually_exclusive_group(required=True)
    target.add_argument("--url", help="a running server, e.g. http://127.0.0.1:8000 (loopback only)")
    target.add_argument("--serve", metavar="MODEL", help="start `prismad serve --model MODEL` on "
                        "a free loopback port for the run")
    h.add_argument("--model", help="with --url: the served model (checkpoint or .onnx) for the "
                   "direct figures")
    h.add_argument("--backend", default="auto", choices=("auto", "torch", "onnx"))
    h.add_argument("--concurrency", default="1,4,16", help="comma list of concurrent clients")
    h.add_argument("--duration-s", type=float, default=20.0, help="seconds per level")
    h.add_argument("--max-requests", type=int, default=None, help="requests per level at most")
    h.add_argument("--sequences", type=int, default=4, help="sequences rendered")
    h.add_argument("--frames", type=int, default=10, help="frames per sequence")
    h.add_argument("--height", type=int, default=900, help="height of the JPEGs sent")
    h.add_argument("--width", type=int, default=1600, help="width of the JPEGs sent")
    h.add_argument("--quality", type=int, default=90, help="JPEG quality")
    h.add_argument("--top-k", type=int, default=None, choices=(1, 2, 3),
                   help="top_k in every request (default: the model's)")
    h.add_argument("--warmup-requests", type=int, default=4)
    h.add_argument("--server-threads", type=int, default=0, help="--threads of the spawned server")
    h.add_argument("--max-batch-size", type=int, default=8, help="of the spawned server")
    h.add_argument("--max-queue-delay-ms", type=float, default=5.0, help="of the spawned server")
    h.add_argument("--direct-threads", type=int, default=0, help="threads of the direct planner "
                   "(0: every thread of the spawned server's budget, else the CPUs available)")
    h.add_argument("--direct-iters", type=int, default=10)
    h.add_argument("--timeout-s", type=float, default=60.0, help="per request")
    h.add_argument("--peer", default=None, metavar="NAMES", help="comma list of peer servers "
                   "run after prismad serve on the same ONNX file, frames and load (naive: "
                   "FastAPI + ONNX Runtime, one request -> one session run, full decode; "
                   "benchmarks/peer.py); needs --serve MODEL.onnx, implies --stateless")
    h.add_argument("--with-full-decode", action="store_true", help="also run prismad serve "
                   "--no-fast-decode (the peers' decode work) on the same load")
    h.add_argument("--interleave", action="store_true", help="with --peer / --with-full-decode: "
                   "start every server at once and run each concurrency level on every server "
                   "in turn (a machine whose speed drifts then shifts them alike)")
    h.add_argument("--stateless", action="store_true", help="frames without sequence_id")
    h.add_argument("--serve-args", default="", metavar="ARGS", help="more flags for the "
                   "spawned prismad serve (and its --no-fast-decode run), e.g. "
                   "\"--decode-workers 2 --max-decode-wait-ms 50\"")
    h.add_argument("--check-frames", type=int, default=4, help="frames whose served "
                   "trajectories are compared with the planner called directly (0: none)")
    _report_options(h, _http)

    q = bench.add_parser(
        "preprocess", help="JPEG decode + resize of a six-camera frame, per decoder",
        description="Decode six 1600x900 JPEGs and resize/crop them to the model input "
                    "(prismad.preprocess), ms of wall time per frame, for each decoder "
                    "available: cv2, PIL, simplejpeg, PyTurboJPEG (one thread), the server's path with "
                    "reduced-size JPEG decoding and without it (six images in parallel, and on "
                    "one thread); then the plan shift of the reduced-size decode against a full "
                    "decode on the http benchmark's frames.")
    q.add_argument("--config", default="tiny,paper", help="comma list of configs (input sizes)")
    q.add_argument("--decoders", default=None, help="comma list of cv2, pil, simplejpeg, "
                   "turbojpeg, server, server-full, server-1t, server-full-1t")
    q.add_argument("--iters", type=int, default=30)
    q.add_argument("--warmup", type=int, default=3)
    q.add_argument("--quality", type=int, default=90)
    q.add_argument("--height", type=int, default=900)
    q.add_argument("--width", type=int, default=1600)
    q.add_argument("--shift-checkpoint", default="auto", metavar="PATH",
                   help="trained checkpoint for the plan shift of the reduced-scale decode "
                   "against a full decode (auto: checkpoints/tiny/stage3 when present)")
    q.add_argument("--shift-frames", type=int, default=12, help="frames of the http benchmark "
                   "the plan shift is measured on (0: no plan shift)")
    _report_options(q, _preprocess, note=False)

    x = bench.add_parser(
        "faults", help="poison inputs, memory bombs and bad connections against a loopback "
        "server: status, healthy after, peak RSS per fault class",
        description="Starts prismad serve on 127.0.0.1 with MODEL and runs every fault class "
                    "of benchmarks/faults.py against it, then a SIGTERM with frames "
                    "in flight. Each row: the status, whether /readyz and a normal frame (same "
                    "answer as before any fault) were fine afterwards, the server's peak RSS.")
    x.add_argument("--serve", metavar="MODEL", help="checkpoint directory or .onnx file to "
                   "serve (default: a seeded random initialisation of --config, saved under "
                   "--workdir: the faults do not depend on the weights)")
    x.add_argument("--config", default="tiny", help="preset of the random model (no --serve)")
    x.add_argument("--workdir", default="runs/bench", help="where the random model is saved")
    x.add_argument("--backend", default="auto", choices=("auto", "torch", "onnx"))
    x.add_argument("--cases", default="", help="comma list of substrings of case names "
                   "(default: all)")
    _report_options(x, _faults, note=False)

    so = bench.add_parser(
        "soak", help="a long open-loop run at a fraction of capacity: nothing lost, memory "
        "flat after the warm-up, then SIGTERM with requests in flight",
        description="Starts prismad serve on 127.0.0.1 with MODEL, measures its capacity "
                    "briefly (closed loop) unless --rate, then posts stateful sequences (frames "
                    "in order) and stateless frames open loop at --fraction of it for "
                    "--duration-s, reading the server's RSS from /proc every --sample-s; then "
                    "SIGTERM with --sigterm-in-flight requests in flight (each must get 200, "
                    "the process must exit 0). Report: requests sent, answered by status, lost, "
                    "latency p50/p99, RSS at the warm-up's end and at the end (growth %%).")
    so.add_argument("--serve", metavar="MODEL", help="checkpoint directory or .onnx file to "
                    "serve (default: a seeded random initialisation of --config, saved under "
                    "--workdir)")
    so.add_argument("--config", default="tiny", help="preset of the random model (no --serve)")
    so.add_argument("--workdir", default="runs/bench", help="where the random model is saved")
    so.add_argument("--backend", default="auto", choices=("auto", "torch", "onnx"))
    so.add_argument("--duration-s", type=float, default=600.0, help="seconds of load")
    so.add_argument("--rate", type=float, default=None, help="frames/s to send (default: "
                    "--fraction of the capacity measured first)")
    so.add_argument("--fraction", type=float, default=0.8, help="of the measured capacity")
    so.add_argument("--capacity-s", type=float, default=20.0, help="seconds of the capacity "
                    "measurement")
    so.add_argument("--capacity-concurrency", type=int, default=8, help="closed-loop clients "
                    "of the capacity measurement")
    so.add_argument("--lanes", type=int, default=4, help="stateful sequences sent at once "
                    "(each frame after the previous one's answer)")
    so.add_argument("--stateless-share", type=float, default=0.25, help="share of the rate "
                    "sent as stateless frames (no sequence_id)")
    so.add_argument("--sequences", type=int, default=4, help="sequences rendered")
    so.add_argument("--frames", type=int, default=10, help="frames per sequence")
    so.add_argument("--height", type=int, default=900, help="height of the JPEGs sent")
    so.add_argument("--width", type=int, default=1600, help="width of the JPEGs sent")
    so.add_argument("--quality", type=int, default=90, help="JPEG quality")
    so.add_argument("--top-k", type=int, default=None, choices=(1, 2, 3))
    so.add_argument("--sample-s", type=float, default=5.0, help="seconds between RSS samples")
    so.add_argument("--warmup-fraction", type=float, default=0.2, help="share of the run "
                    "after which the RSS growth is measured")
    so.add_argument("--sigterm", action=argparse.BooleanOptionalAction, default=True,
                    help="end with SIGTERM while requests are in flight")
    so.add_argument("--sigterm-in-flight", type=int, default=8, help="requests in flight at "
                    "the SIGTERM")
    so.add_argument("--server-threads", type=int, default=0, help="--threads of the server")
    so.add_argument("--max-batch-size", type=int, default=8, help="of the server")
    so.add_argument("--max-queue-delay-ms", type=float, default=5.0, help="of the server")
    so.add_argument("--timeout-s", type=float, default=60.0, help="per request (no answer "
                    "within it: lost)")
    _report_options(so, _soak)

    st = bench.add_parser(
        "state", help="bytes per sequence and store work per frame, memory vs Redis",
        description="Sizes of a sequence's state and last answer per config (from the tensor "
                    "interface, no model run), the sequence store's work per frame against the "
                    "in-memory store and a Redis on loopback (started for the run unless "
                    "--redis-url), and the added latency per frame through the engine.")
    st.add_argument("--configs", default="tiny,paper", help="comma list of xs, tiny, paper")
    st.add_argument("--iters", type=int, default=200, help="frames per store (paper: a quarter)")
    st.add_argument("--engine-config", default="tiny", help="config of the end-to-end engine "
                    "comparison (random weights; empty: skip it)")
    st.add_argument("--engine-frames", type=int, default=60)
    st.add_argument("--threads", type=int, default=1)
    st.add_argument("--redis-url", default=None, help="a running Redis (loopback) instead of "
                    "a redis-server started for the run")
    _report_options(st, _state)

    sc = bench.add_parser(
        "scale", help="Ray Serve throughput at one concurrency per replica count and batcher",
        description="Starts Ray and a Redis on this machine, deploys serving.ray_app with each "
                    "replica count (and each batching: the engine's own batcher or Ray Serve's "
                    "@serve.batch) and drives POST /v1/plan with whole sequences at "
                    "--concurrency clients (loopback only).")
    sc.add_argument("--model", default=None, help="checkpoint directory or .onnx file "
                    "(default: a seeded random model of --config, saved for the run)")
    sc.add_argument("--config", default="tiny", help="config of the random model")
    sc.add_argument("--backend", default="auto", choices=("auto", "torch", "onnx"))
    sc.add_argument("--replicas", default="1,2", help="comma list of replica counts")
    sc.add_argument("--batching", default="engine,serve", help="engine, serve or both")
    sc.add_argument("--concurrency", type=int, default=16)
    sc.add_argument("--duration-s", type=float, default=20.0, help="seconds per level")
    sc.add_argument("--height", type=int, default=900, help="height of the JPEGs sent")
    sc.add_argument("--width", type=int, default=1600, help="width of the JPEGs sent")
    sc.add_argument("--replica-cpus", type=float, default=1.0, help="CPUs Ray reserves per "
                    "replica")
    sc.add_argument("--threads", type=int, default=1, help="--threads of each replica")
    sc.add_argument("--redis-url", default=None)
    _report_options(sc, _scale)

    r = bench.add_parser(
        "precision", help="the ONNX export at fp32 / fp16 / int8: speed and accuracy change",
        description="Export CHECKPOINT at each precision (prismad export --precision), time the "
                    "full model per precision in one interleaved bench fps run, and run each "
                    "file over synthetic val scenes: L2, collision, detection and map mAP "
                    "against fp32; the experts' If gates checked in every variant.")
    r.add_argument("--checkpoint", required=True, help="stage-3 checkpoint (accuracy and speed)")
    r.add_argument("--precisions", default="fp32,fp16,int8")
    r.add_argument("--split", default="val", choices=("val", "test", "turning"))
    r.add_argument("--num-scenes", type=int, default=10, help="scenes of the split (40 frames each)")
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--iters", type=int, default=20, help="timed calls per precision")
    r.add_argument("--warmup", type=int, default=2)
    r.add_argument("--speed-config", default=None, help="also time this config with random "
                   "weights (e.g. paper)")
    r.add_argument("--calibration-frames", type=int, default=8)
    r.add_argument("--workdir", default="runs/bench")
    _report_options(r, _precision)

    g = bench.add_parser("gemm", help="the machine's fp32 GEMM peak (torch.mm)",
                         description="Best GFLOP/s of square torch.mm over a few sizes: the peak "
                         "`bench fps` reports efficiency against.")
    g.add_argument("--threads", type=int, default=0)
    g.add_argument("--device", default="cpu")
    g.add_argument("--dtype", default="float32", choices=("float32", "float16", "bfloat16"))
    g.add_argument("--sizes", default="1024,2048")
    _report_options(g, _gemm, note=False, markdown=False)
