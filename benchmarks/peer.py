"""The serving stack a user would write first, beside ``prismad serve`` in ``prismad bench http
--peer naive``: FastAPI + ONNX Runtime, one request -> one ``session.run``.

Same ONNX file, same wire format (``POST /v1/plan``, multipart: six JPEG/PNG parts named by
camera + a ``meta`` JSON part), same answer fields the load generator reads (``trajectory``,
``batch_size``), so the load generator and the frames are the same for both. What it does per
request, as a naive server would: Starlette's form parsing, a full ``cv2.imdecode`` of every
image, BGR -> RGB, THE preprocessing (:func:`prismad.preprocess.preprocess_frame`, the
model's camera rig for the geometry), one ``InferenceSession.run`` at batch 1 with a fresh
(empty) temporal state: stateless, no batching, no reduced decode, ``json`` answers. The
session uses ONNX Runtime's default options except the intra-op thread count.

``python -m benchmarks.peer --model MODEL.onnx --port P [--threads N]`` serves it on
127.0.0.1 (what the benchmark starts in a child process).
"""

# no `from __future__ import annotations`: FastAPI reads the route's `Request` annotation
import argparse
import json
import time
from pathlib import Path

import numpy as np

PEERS = ("naive",)


class NaivePlanner:
    """An ``onnxruntime.InferenceSession`` on the exported model, fed one frame at a time."""

    def __init__(self, path: str | Path, threads: int = 0):
        import onnxruntime as ort

        from export.ort_planner import verify_model_bytes
        from prismad.interface import empty_state, input_specs

        path = Path(path)
        self.metadata, self.cfg, _ = verify_model_bytes(path.read_bytes(), str(path))
        so = ort.SessionOptions()
        if threads:
            so.intra_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.dtypes = {s.name: s.numpy_dtype for s in input_specs(self.cfg)}
        self.state = {f"state_{k}": np.ascontiguousarray(v)
                      for k, v in empty_state(self.cfg, 1).items()}
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = {}
        for name in self.input_names:
            if name in self.state:
                feeds[name] = self.state[name]
            else:
                feeds[name] = np.ascontiguousarray(np.asarray(inputs[name], self.dtypes[name])[None])
        values = self.session.run(self.output_names, feeds)
        return dict(zip(self.output_names, values))


def naive_inputs(cfg, images: dict[str, bytes], meta: dict) -> dict[str, np.ndarray]:
    """Full decode + THE preprocessing with the model's rig; the meta's command, ego status and
    pose; top-K and experts the model's defaults; dt 0 (stateless)."""
    import cv2

    from prismad.config import CAMERA_NAMES
    from prismad.camera import default_rig, native_hw
    from prismad.preprocess import adjust_intrinsics, preprocess_frame
    from prismad.interface import input_defaults

    decoded = [cv2.cvtColor(cv2.imdecode(np.frombuffer(images[n], np.uint8), cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB) for n in CAMERA_NAMES]
    ks, ts = default_rig()
    ks = np.stack([adjust_intrinsics(k, native_hw(), im.shape[:2]) for k, im in zip(ks, decoded)])
    pix, ego2img = preprocess_frame(decoded, ks, ts, cfg.image_height, cfg.image_width)
    inputs = dict(input_defaults(cfg))
    inputs.update(images=pix, ego2img=ego2img, command=np.int64(meta.get("command", 2)),
                  dt=np.float32(0.0))
    if meta.get("ego_status") is not None:
        inputs["ego_status"] = np.asarray(meta["ego_status"], np.float32)
    if meta.get("ego2world") is not None:
        inputs["ego2world"] = np.asarray(meta["ego2world"], np.float32)
    return inputs


def create_naive_app(model: str | Path, threads: int = 0):
    """The naive server as a FastAPI app."""
    from fastapi import FastAPI, HTTPException, Request
    from fastapi.responses import JSONResponse

    from prismad.config import CAMERA_NAMES

    planner = NaivePlanner(model, threads)
    app = FastAPI(title="naive FastAPI + ONNX Runtime peer")

    @app.get("/readyz")
    def ready():
        return {"status": "ready"}

    @app.get("/v1/model")
    def model_info():
        return {"id": "naive-onnxruntime", "backend": "onnx", "config": planner.cfg.name,
                "decode": {"fast_decode": False, "jpeg_reduction": "none (full decode)"}}

    @app.post("/v1/plan")
    async def plan(request: Request):  # a plain `def` would run in the thread pool anyway
        t0 = time.perf_counter()
        form = await request.form()
        try:
            meta = json.loads(form["meta"])
            images = {n: await form[n].read() for n in CAMERA_NAMES}
        except (KeyError, AttributeError, ValueError) as exc:
            raise HTTPException(400, f"bad frame: {exc}") from None
        t1 = time.perf_counter()
        inputs = naive_inputs(planner.cfg, images, meta)
        t2 = time.perf_counter()
        out = planner.run(inputs)
        t3 = time.perf_counter()
        return JSONResponse({
            "trajectory": np.asarray(out["plan"][0], np.float64).round(4).tolist(),
            "plan_mode_scores": [float(v) for v in out["plan_mode_scores"][0]],
            "batch_size": 1,
            "timing_ms": {"decode": round((t2 - t1) * 1e3, 3), "queue": 0.0,
                          "inference": round((t3 - t2) * 1e3, 3),
                          "total": round((time.perf_counter() - t0) * 1e3, 3)}})

    return app


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.peer", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="the .onnx file (prismad export)")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--threads", type=int, default=0, help="ONNX Runtime intra-op threads "
                   "(0: its default, every core)")
    p.add_argument("--peer", default="naive", choices=PEERS)
    args = p.parse_args(argv)
    import uvicorn

    uvicorn.run(create_naive_app(args.model, args.threads), host="127.0.0.1", port=args.port,
                log_level="warning")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
