"""Frames per second of the synthetic world: render (six cameras) + ground truth, one core.

    python benchmarks/world_fps.py --json runs/world_fps.json

Simulation (scene generation) is timed separately: it happens once per scene, not per frame.
"""

from __future__ import annotations

import argparse
import json
import os
import time

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Synthetic world FPS (render + ground truth), single core.")
    p.add_argument("--scenes", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    cv2.setNumThreads(1)
    import torch

    torch.set_num_threads(1)
    from prismad.data.groundtruth import frame_ground_truth
    from prismad.data.render import SceneCamera
    from prismad.data.world import load_split_scene

    t0 = time.perf_counter()
    scenes = [load_split_scene("val", i) for i in range(args.scenes)]
    sim_s = (time.perf_counter() - t0) / args.scenes
    out = {"scenes": args.scenes, "frames_per_scene": 40, "simulation_s_per_scene": round(sim_s, 3),
           "threads": 1}
    for name, (h, w) in {"tiny": (96, 256), "paper": (256, 704)}.items():
        render_t = gt_t = 0.0
        frames = 0
        for sc in scenes:
            cam = SceneCamera(sc, h, w)
            for f in range(40):
                a = time.perf_counter()
                cam.render(f)
                b = time.perf_counter()
                frame_ground_truth(sc, f)
                c = time.perf_counter()
                render_t += b - a
                gt_t += c - b
                frames += 1
        out[name] = {"height": h, "width": w, "fps_render_plus_gt": round(frames / (render_t + gt_t), 1),
                     "fps_render": round(frames / render_t, 1), "ms_gt": round(1000 * gt_t / frames, 2)}
    print(json.dumps(out, indent=2))
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
