"""``prismad bench preprocess``: decode + resize of six 1600x900 JPEGs to the model input.

The frame is one rendered frame of the synthetic world at the native 1600x900 size, JPEG
encoded (OpenCV, quality ``quality``). For each decoder the project supports, one "frame" is
six JPEG decodes plus THE preprocessing (:func:`prismad.preprocess.preprocess_frame`:
scale to the input width, crop from the top, intrinsics adjusted):

- ``cv2``: ``cv2.imdecode`` at full size, BGR -> RGB, ``preprocess_frame``;
- ``pil`` (when Pillow is installed): ``PIL.Image.open(...).convert("RGB")``, ``preprocess_frame``;
- ``server``: the server's path, :func:`serving.frames.decode_frame` with reduced-size JPEG
  decoding (libjpeg DCT scaling by 1/2, 1/4 or 1/8 when the image is that much wider than the
  input), exactly what a ``POST /v1/plan`` with JPEG parts costs before batching;
- ``server-full``: the same function with reduced decoding off (``--no-fast-decode``);
- ``server-1t`` / ``server-full-1t``: the server's path with the six images decoded one
  after the other on one thread (``parallel=False``), to show what the parallel decode buys;
- ``simplejpeg`` (when installed): ``simplejpeg.decode_jpeg`` at the same DCT scale as the
  server, then the same fused resize/crop (libjpeg-turbo both; a side-by-side of the binding);
- ``floor`` / ``floor-1t``: the least any decode of these bytes costs here, to set the
  targets against: the six JPEGs decoded at 1/8 scale (libjpeg's DC-only path: the entropy
  decoding and hardly anything else) with no resize, in parallel on the server's pool and on
  one thread;
- ``turbojpeg`` (when PyTurboJPEG and the system's libturbojpeg are installed): the same
  through TurboJPEG's own API (``TurboJPEG.decode`` with the same scaling factor), the
  system's libjpeg-turbo build instead of the one inside the OpenCV wheel.

OpenCV's own threading is off (``cv2.setNumThreads(1)``); ``cv2``, ``pil``, ``simplejpeg``,
``turbojpeg`` and the ``-1t`` rows run on one thread, ``server``, ``server-full`` and ``floor``
decode a frame's six images in parallel on the server's image pool (every CPU available).
Milliseconds of wall time per frame (six images), median and p90 over ``iters`` frames after
warm-up, plus the decode share. The decoders take turns frame by frame (round robin), so that
a drift of the machine's speed shifts every row alike.

The plan shift (``shift``): the frames of ``prismad bench http`` (the same rendered
sequences), each planned from a reduced-scale decode (``fast``) and from a full decode with
a trained checkpoint (default ``checkpoints/tiny/stage3``), fresh state per frame: the
largest waypoint coordinate difference in metres, over all frames.
"""

from __future__ import annotations

import io
import time

import numpy as np

from benchmarks.common import latency_summary, machine_info

DECODERS = ("cv2", "pil", "simplejpeg", "turbojpeg", "floor", "floor-1t", "server", "server-full", "server-1t", "server-full-1t")


def make_jpegs(height: int = 900, width: int = 1600, quality: int = 90) -> tuple[list[bytes], dict]:
    import cv2

    from prismad.data.dataset import WorldDataset

    ds = WorldDataset("val", 1, height, width, keep_scenes=1)
    item = ds.numpy_item(ds.index(0, 5))
    jpegs = []
    for img in item["images"]:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        jpegs.append(buf.tobytes())
    return jpegs, {"height": height, "width": width, "quality": quality,
                   "bytes_per_frame": sum(len(j) for j in jpegs)}


def _turbojpeg():
    """A ``TurboJPEG`` handle, or None when PyTurboJPEG or its shared library is missing."""
    try:
        from turbojpeg import TurboJPEG

        return TurboJPEG()
    except (ImportError, OSError, RuntimeError):  # no package / no libturbojpeg / wrong version
        return None


def _decoders(cfg, available_pil: bool, available_sj: bool = False, tj=None):
    import cv2

    from prismad.config import CAMERA_NAMES
    from prismad.camera import default_rig, native_hw
    from prismad.preprocess import adjust_intrinsics, preprocess_frame, preprocess_into
    from serving.frames import decode_frame
    from serving.schemas import FrameMeta

    ks, ts = default_rig()
    h, w = cfg.image_height, cfg.image_width
    meta = FrameMeta(command=2)

    def prep(images):
        k = np.stack([adjust_intrinsics(k0, native_hw(), im.shape[:2]) for k0, im in zip(ks, images)])
        return preprocess_frame(images, k, ts, h, w)

    def cv2_decode(jpegs):
        return [cv2.cvtColor(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR),
                             cv2.COLOR_BGR2RGB) for j in jpegs]

    def pil_decode(jpegs):
        from PIL import Image

        return [np.asarray(Image.open(io.BytesIO(j)).convert("RGB")) for j in jpegs]

    def server(fast, parallel=True):
        def run(jpegs):
            parts = dict(zip(CAMERA_NAMES, jpegs))
            return decode_frame(cfg, parts, meta, fast=fast, parallel=parallel)
        return run

    def at_server_scale(width_of, decode_at):
        """Six decodes at the server's DCT scale: ``decode_at(jpeg, width, reduction)``."""
        from serving.frames import jpeg_reduction

        def run(jpegs):
            return [decode_at(j, wd, jpeg_reduction(wd, cfg.image_width)) for j, wd in
                    ((j, width_of(j)) for j in jpegs)]
        return run

    def sj_decode(jpegs):
        import simplejpeg

        return at_server_scale(lambda j: simplejpeg.decode_jpeg_header(j)[1],
                               lambda j, wd, r: simplejpeg.decode_jpeg(j, colorspace="RGB", min_width=-(-wd // r),
                                                                       min_height=1))(jpegs)

    def tj_decode(jpegs):
        from turbojpeg import TJPF_RGB

        return at_server_scale(lambda j: tj.decode_header(j)[0],
                               lambda j, wd, r: tj.decode(j, TJPF_RGB, scaling_factor=(1, r) if r > 1 else None))(jpegs)

    def sj_prep(images):
        pix = np.empty((len(images), h, w, 3), np.uint8)
        for i, im in enumerate(images):
            preprocess_into(im, pix[i])
        return pix

    out = {"cv2": (cv2_decode, prep)}
    if available_pil:
        out["pil"] = (pil_decode, prep)
    if available_sj:
        out["simplejpeg"] = (sj_decode, sj_prep)
    if tj is not None:
        out["turbojpeg"] = (tj_decode, sj_prep)

    def floor(parallel):
        from serving.frames import image_pool

        flag = cv2.IMREAD_REDUCED_COLOR_8

        def one(j):
            return cv2.imdecode(np.frombuffer(j, np.uint8), flag)

        def run(jpegs):
            return list(image_pool().map(one, jpegs)) if parallel else [one(j) for j in jpegs]
        return run

    out["floor"] = (None, floor(True))
    out["floor-1t"] = (None, floor(False))
    out["server"] = (None, server(True))
    out["server-full"] = (None, server(False))
    out["server-1t"] = (None, server(True, False))
    out["server-full-1t"] = (None, server(False, False))
    return out


def run_preprocess(configs=("tiny", "paper"), iters: int = 30, warmup: int = 3,
                   quality: int = 90, height: int = 900, width: int = 1600,
                   decoders=None, shift_checkpoint: str | None = "auto", shift_frames: int = 12,
                   log=print) -> dict:
    import cv2

    from prismad.config import get_config
    from serving.frames import image_pool

    if iters < 1 or warmup < 0:
        raise ValueError("--iters must be >= 1 and --warmup >= 0")
    try:
        import PIL  # noqa: F401

        have_pil = True
    except ImportError:
        have_pil = False
    try:
        import simplejpeg  # noqa: F401

        have_sj = True
    except ImportError:
        have_sj = False
    tj = _turbojpeg()
    cv2.setNumThreads(1)
    pool_threads = image_pool()._max_workers
    jpegs, frame = make_jpegs(height, width, quality)
    rows = []
    for name in configs:
        cfg = get_config(name)
        table = _decoders(cfg, have_pil, have_sj, tj)
        wanted = decoders or list(table)
        unknown = [d for d in wanted if d not in DECODERS]
        if unknown:
            raise ValueError(f"--decoders: {unknown[0]} is not one of {', '.join(DECODERS)}")
        present = []
        for dec in wanted:
            if dec in table:
                present.append(dec)
            else:
                log(f"  {dec}: not installed, skipped")
        # round robin: each iteration times one frame of every decoder in turn, so that a
        # drift of the machine's speed during the run shifts every row alike
        total = {d: [] for d in present}
        decode_only = {d: [] for d in present}
        for i in range(warmup + iters):
            for dec in present:
                decode, finish = table[dec]
                t0 = time.perf_counter()
                if decode is None:
                    finish(jpegs)
                    t1 = None
                else:
                    images = decode(jpegs)
                    t1 = time.perf_counter()
                    finish(images)
                t2 = time.perf_counter()
                if i >= warmup:
                    total[dec].append(t2 - t0)
                    if t1 is not None:
                        decode_only[dec].append(t1 - t0)
        for dec in present:
            threads = pool_threads if dec in ("server", "server-full", "floor") else 1
            row = {"config": cfg.name, "input": f"{cfg.image_width}x{cfg.image_height}",
                   "decoder": dec, "threads": threads, "iterations": iters,
                   **latency_summary(total[dec], "ms_per_frame")}
            if decode_only[dec]:
                med = float(np.median(decode_only[dec]))
                row["decode_ms_p50"] = round(med * 1e3, 3)
                row["decode_share"] = round(med / float(np.median(total[dec])), 3)
            rows.append(row)
            log(f"  {cfg.name} {dec}: {row['ms_per_frame_p50']:.2f} ms per frame (six images)")
    shift = None
    if shift_checkpoint:
        shift = plan_shift_report(shift_checkpoint, shift_frames, height, width, quality, log)
    return {"benchmark": "preprocess", "machine": machine_info(pool_threads), "frame": frame,
            "threads": pool_threads, "rows": rows, "plan_shift": shift}


DEFAULT_SHIFT_CHECKPOINT = "checkpoints/tiny/stage3"


def plan_shifts(planner, frames: list[dict], fast: bool = True, parallel: bool = True) -> list[float]:
    """Per frame (``{"parts": camera -> JPEG bytes, "meta": FrameMeta fields}``): the largest
    |waypoint difference| (m) between the plan from the server's decode with ``fast`` and the
    plan from a full decode, each frame planned alone with fresh state."""
    from serving.frames import decode_frame
    from serving.schemas import FrameMeta

    def plan(row):
        inputs = {k: np.asarray(v)[None] for k, v in row.items()}
        inputs["dt"] = np.zeros(1, np.float32)
        out, _ = planner.plan(inputs, planner.initial_state(1))
        return np.asarray(out["plan"][0], np.float64)

    shifts = []
    for fr in frames:
        meta = FrameMeta(**fr["meta"])
        full = plan(decode_frame(planner.cfg, fr["parts"], meta, fast=False, parallel=parallel))
        got = plan(decode_frame(planner.cfg, fr["parts"], meta, fast=fast, parallel=parallel))
        shifts.append(float(np.abs(got - full).max()))
    return shifts


def plan_shift_report(checkpoint: str, n_frames: int, height: int, width: int, quality: int,
                      log=print) -> dict | None:
    """The plan shift of the server's reduced-scale decode on the http benchmark's frames
    (its :class:`~benchmarks.http_load.Corpus`: 4 sequences, cycled), or None without the
    checkpoint."""
    from pathlib import Path

    from benchmarks.http_load import Corpus
    from serving.frames import describe_decode

    auto = checkpoint == "auto"
    if auto:
        checkpoint = DEFAULT_SHIFT_CHECKPOINT
        if not Path(checkpoint).is_dir():
            log(f"  plan shift: no {checkpoint}, skipped")
            return None
    from prismad.planner import TorchPlanner

    try:
        planner = TorchPlanner.from_checkpoint(checkpoint, threads=1)
    except ValueError as exc:
        if not auto:
            raise
        log(f"  plan shift: {checkpoint} does not load ({exc}), skipped")
        return None
    sequences = max(1, min(4, n_frames))
    corpus = Corpus(sequences, -(-n_frames // sequences), height, width, quality)
    frames = [f for i in range(corpus.frames // sequences) for f in
              (seq[i] for seq in corpus.sequences)][:n_frames]
    shifts = plan_shifts(planner, frames, fast=True)
    out = {"checkpoint": str(checkpoint), "config": planner.cfg.name, "frames": len(frames),
           "decode": describe_decode(planner.cfg, True)["jpeg_reduction"],
           "max_m": round(max(shifts), 5), "mean_m": round(float(np.mean(shifts)), 5),
           "per_frame_m": [round(v, 5) for v in shifts]}
    log(f"  plan shift ({planner.cfg.name}, {out['decode']} vs full decode, {len(frames)} "
        f"frames): max {out['max_m']:.4f} m, mean {out['mean_m']:.4f} m")
    return out


def preprocess_markdown(report: dict) -> str:
    m, f = report["machine"], report["frame"]
    lines = [
        "# PrismAD preprocessing: six JPEGs to the model input",
        "",
        f"- Date (UTC): {m['date_utc']}",
        f"- Machine: {m['cpu']}; OpenCV {m.get('cv2')}, Pillow {m.get('PIL')}; the server rows "
        f"decode six images in parallel on {report.get('threads', 1)} threads, the others on one",
        f"- Frame: six {f['width']}x{f['height']} JPEGs (quality {f['quality']}, "
        f"{f['bytes_per_frame'] / 1e6:.2f} MB per frame), a rendered frame of the synthetic world",
        f"- Load: {m['load']}",
        "",
        "| Config (input) | Decoder | threads | ms / frame p50 | p90 | decode share |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        share = f"{r['decode_share'] * 100:.0f}%" if "decode_share" in r else "(one call)"
        lines.append(f"| {r['config']} ({r['input']}) | {r['decoder']} | {r.get('threads', 1)} "
                     f"| {r['ms_per_frame_p50']:.2f} | {r['ms_per_frame_p90']:.2f} | {share} |")
    lines += ["", "`server` is `serving.frames.decode_frame` (reduced-size JPEG decoding on, the "
              "six images in parallel), `server-full` the same with it off, `-1t` the same on "
              "one thread; `floor` the six JPEGs decoded at 1/8 scale with no resize (the "
              "entropy decoding, the least any decode of these bytes costs)."]
    sh = report.get("plan_shift")
    if sh:
        lines += ["", f"Plan shift of the server's decode ({sh['decode']}, config {sh['config']}) "
                  f"against a full decode, {sh['frames']} frames of the http benchmark, "
                  f"`{sh['checkpoint']}`: max {sh['max_m']:.4f} m, mean {sh['mean_m']:.4f} m."]
    return "\n".join(lines) + "\n"
