"""A scene of the synthetic world as a video of the viewer's panels (``prismad demo --video``).

The frames are those ``POST /v1/demo/frames`` serves (:mod:`prismad.data.playback`: 16:9
camera images with their calibration), preprocessed by THE preprocessing function and planned
in sequence with the temporal state carried, as the server does for a client. Each frame's
panels (:func:`prismad.eval.panels.frame_panel`) are one video frame. MP4 (H.264, yuv420p)
through imageio's ffmpeg (the ``video`` extra: imageio-ffmpeg's wheel carries the binary);
without it, OpenCV's MPEG-4 Part 2 writer (plays in VLC/ffplay, not in every browser).
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import numpy as np

from prismad.config import COMMANDS


class _Writer:
    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        self.path, self.fps, self.size = path, fps, size
        if importlib.util.find_spec("imageio") and importlib.util.find_spec("imageio_ffmpeg"):
            import imageio.v2 as iio

            self.codec = "h264"
            self._w = iio.get_writer(str(path), format="FFMPEG", mode="I", fps=fps,
                                     codec="libx264", pixelformat="yuv420p", quality=7,
                                     macro_block_size=16, ffmpeg_log_level="error")
            self._append = self._w.append_data
        else:
            import cv2

            self.codec = "mp4v"
            self._w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
            if not self._w.isOpened():
                raise RuntimeError(f"{path}: OpenCV cannot write MP4 here; install the video "
                                   "extra (pip install 'prismad[video]')")
            self._append = lambda rgb: self._w.write(np.ascontiguousarray(rgb[..., ::-1]))

    def append(self, rgb: np.ndarray) -> None:
        self._append(rgb)

    def close(self) -> None:
        (self._w.close if self.codec == "h264" else self._w.release)()


def scene_video(planner, path: str | Path, split: str = "val", scene: int = 0,
                start: int = 0, frames: int | None = None, top_k: int | None = None,
                fps: float = 2.0, width: int = 480, progress: bool = True) -> dict:
    """Plan ``frames`` frames (default: to the scene's end) of scene ``scene`` of ``split``
    with ``planner`` (any planner backend) and write the panels to ``path``. Returns a summary."""
    from tqdm import tqdm

    from prismad.data.playback import SceneFrames
    from prismad.preprocess import preprocess_frame
    from prismad.eval.panels import answer_from_outputs, frame_panel

    cfg = planner.cfg
    k = cfg.default_top_k if top_k is None else int(top_k)
    source = SceneFrames(split, scene, width)
    stop = len(source) if frames is None else min(len(source), start + int(frames))
    if not 0 <= start < stop:
        raise ValueError(f"no frames to write: start {start}, frames {frames}, scene of "
                         f"{len(source)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    state, prev_t, shown = planner.initial_state(1), None, []
    l2 = []
    try:
        for i in tqdm(range(start, stop), desc="video", disable=not progress, leave=False):
            f = source.frame(i)
            t0 = time.perf_counter()
            pix, ego2img = preprocess_frame(f.images, source.intrinsics, source.cam2ego,
                                            cfg.image_height, cfg.image_width)
            t1 = time.perf_counter()
            t_us = f.meta["timestamp_us"]
            inputs = {"images": pix[None], "ego2img": ego2img[None],
                      "command": np.array([f.meta["command"]], np.int64),
                      "ego_status": np.array([f.meta["ego_status"]], np.float32),
                      "ego2world": np.array([f.meta["ego2world"]], np.float32),
                      "dt": np.array([0.0 if prev_t is None else (t_us - prev_t) / 1e6], np.float32),
                      "top_k": np.array([k], np.int64), "expert_mask": np.ones((1, 3), bool)}
            out, state = planner.plan(inputs, state)
            t2 = time.perf_counter()
            prev_t = t_us
            row = {name: v[0] for name, v in out.items()}
            timing = {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3}
            answer = answer_from_outputs(row, f.meta["command"], timing)
            shown.append(t2 - t0)
            fps_model = len(shown[-10:]) / sum(shown[-10:])
            gt = f.ground_truth
            truth = np.asarray(gt["ego_future"], np.float64).reshape(-1, 2)
            if len(truth):
                l2.append(float(np.linalg.norm(row["plan"][:len(truth)] - truth, axis=-1).mean()))
            flags = [n for n in ("must_slow", "hazard") if gt[n]]
            info = (f"{split} scene {scene}  frame {i + 1}/{len(source)}  "
                    f"{COMMANDS[f.meta['command']]}  {gt['speed']:.1f} m/s  top-K {k}"
                    + (f"  {', '.join(flags)}" if flags else ""))
            pic = frame_panel(f.images, answer, gt, info, fps_model)
            if writer is None:
                writer = _Writer(path, fps, (pic.shape[1], pic.shape[0]))
            writer.append(pic)
    finally:
        if writer is not None:
            writer.close()
    return {"path": str(path), "frames": stop - start, "fps": fps, "codec": writer.codec,
            "size": list(writer.size), "split": split, "scene": scene, "seed": source.seed,
            "top_k": k, "model": getattr(planner, "model_id", cfg.name),
            "l2_mean_m": round(float(np.mean(l2)), 4) if l2 else None}
