"""``prismad bench preprocess``: decode + resize of six 1600x900 JPEGs to the model input.

The frame is one rendered frame of the synthetic world at the native 1600x900 size, JPEG
encoded (OpenCV, quality ``quality``). For each decoder the project supports, one "frame" is
six JPEG decodes plus THE preprocessing (:func:`prismad.data.preprocess.preprocess_frame`:
scale to the input width, crop from the top, intrinsics adjusted):

- ``cv2``: ``cv2.imdecode`` at full size, BGR -> RGB, ``preprocess_frame``;
- ``pil`` (when Pillow is installed): ``PIL.Image.open(...).convert("RGB")``, ``preprocess_frame``;
- ``server``: the server's path, :func:`serving.frames.decode_frame` with reduced-size JPEG
  decoding (libjpeg DCT scaling by 1/2, 1/4 or 1/8 when the image is that much wider than the
  input), exactly what a ``POST /v1/plan`` with JPEG parts costs before batching;
- ``server-full``: the same function with reduced decoding off (``--no-fast-decode``).

Single-threaded (``cv2.setNumThreads(1)``, as one decode-pool worker), milliseconds per frame
(six images), median and p90 over ``iters`` frames after warm-up, plus the decode share.
"""

from __future__ import annotations

import io
import time

import numpy as np

from benchmarks.common import latency_summary, machine_info

DECODERS = ("cv2", "pil", "server", "server-full")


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


def _decoders(cfg, available_pil: bool):
    import cv2

    from prismad.config import CAMERA_NAMES
    from prismad.data.cameras import default_rig, native_hw
    from prismad.data.preprocess import adjust_intrinsics, preprocess_frame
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

    def server(fast):
        def run(jpegs):
            parts = dict(zip(CAMERA_NAMES, jpegs))
            return decode_frame(cfg, parts, meta, fast=fast)
        return run

    out = {"cv2": (cv2_decode, prep)}
    if available_pil:
        out["pil"] = (pil_decode, prep)
    out["server"] = (None, server(True))
    out["server-full"] = (None, server(False))
    return out


def run_preprocess(configs=("tiny", "paper"), iters: int = 30, warmup: int = 3,
                   quality: int = 90, height: int = 900, width: int = 1600,
                   decoders=None, log=print) -> dict:
    import cv2

    from prismad.config import get_config

    if iters < 1 or warmup < 0:
        raise ValueError("--iters must be >= 1 and --warmup >= 0")
    try:
        import PIL  # noqa: F401

        have_pil = True
    except ImportError:
        have_pil = False
    cv2.setNumThreads(1)
    jpegs, frame = make_jpegs(height, width, quality)
    rows = []
    for name in configs:
        cfg = get_config(name)
        table = _decoders(cfg, have_pil)
        wanted = decoders or list(table)
        unknown = [d for d in wanted if d not in DECODERS]
        if unknown:
            raise ValueError(f"--decoders: {unknown[0]} is not one of {', '.join(DECODERS)}")
        for dec in wanted:
            if dec not in table:
                log(f"  {dec}: not installed, skipped")
                continue
            decode, finish = table[dec]
            total, decode_only = [], []
            for i in range(warmup + iters):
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
                    total.append(t2 - t0)
                    if t1 is not None:
                        decode_only.append(t1 - t0)
            row = {"config": cfg.name, "input": f"{cfg.image_width}x{cfg.image_height}",
                   "decoder": dec, "iterations": iters,
                   **latency_summary(total, "ms_per_frame")}
            if decode_only:
                row["decode_ms_p50"] = round(float(np.median(decode_only)) * 1e3, 3)
                row["decode_share"] = round(float(np.median(decode_only)) / float(np.median(total)), 3)
            rows.append(row)
            log(f"  {cfg.name} {dec}: {row['ms_per_frame_p50']:.2f} ms per frame (six images)")
    return {"benchmark": "preprocess", "machine": machine_info(1), "frame": frame,
            "threads": 1, "rows": rows}


def preprocess_markdown(report: dict) -> str:
    m, f = report["machine"], report["frame"]
    lines = [
        "# PrismAD preprocessing: six JPEGs to the model input",
        "",
        f"- Date (UTC): {m['date_utc']}",
        f"- Machine: {m['cpu']}, one thread; OpenCV {m.get('cv2')}, Pillow {m.get('PIL')}",
        f"- Frame: six {f['width']}x{f['height']} JPEGs (quality {f['quality']}, "
        f"{f['bytes_per_frame'] / 1e6:.2f} MB per frame), a rendered frame of the synthetic world",
        f"- Load: {m['load']}",
        "",
        "| Config (input) | Decoder | ms / frame p50 | p90 | decode share |",
        "|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        share = f"{r['decode_share'] * 100:.0f}%" if "decode_share" in r else "(one call)"
        lines.append(f"| {r['config']} ({r['input']}) | {r['decoder']} | {r['ms_per_frame_p50']:.2f} "
                     f"| {r['ms_per_frame_p90']:.2f} | {share} |")
    lines += ["", "`server` is `serving.frames.decode_frame` (reduced-size JPEG decoding on), "
              "`server-full` the same with it off."]
    return "\n".join(lines) + "\n"
