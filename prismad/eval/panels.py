"""The viewer's panels as one image (OpenCV): six cameras, BEV, expert weights, timing.

``GET /viewer`` draws these in the browser from ``/v1/plan`` answers; ``prismad demo --video``
draws the same panels here, frame after frame, from the same answer format
(:func:`answer_from_outputs` turns the planner's outputs into it), so a video looks like the page.
Colours, ranges and thresholds follow ``serving/static/viewer.js``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from prismad.config import CAMERA_NAMES, COMMANDS, DET_CLASSES, EXPERT_NAMES, MAP_CLASSES

TILE = (320, 180)  # one camera tile (w, h)
BEV_SIZE = 368
STRIP_H = 120
LATERAL, BACK, SPAN = 30.0, 12.0, 60.0  # BEV: +-30 m left/right, 12 m behind, 60 m tall
AGENT_MIN_SCORE = MAP_MIN_SCORE = 0.3

BG, PANEL, TEXT, DIM = (21, 23, 27), (30, 33, 39), (221, 225, 232), (138, 145, 156)
EXPERT_RGB = {"interaction": (208, 64, 64), "geometry": (58, 159, 58), "intent": (74, 112, 208)}
MAP_RGB = {"divider": (240, 160, 48), "ped_crossing": (64, 160, 255), "boundary": (232, 232, 232)}
PLAN, MODES, GT, AGENT, GTBOX, EGO = ((255, 64, 64), (255, 128, 128), (48, 208, 96),
                                      (176, 128, 255), (154, 160, 170), (255, 80, 200))
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _pts(a) -> list:
    return np.round(np.asarray(a, np.float64), 4).tolist()


def answer_from_outputs(outputs: dict, command: int, timing_ms: dict | None = None) -> dict:
    """One row of the planner's outputs (no batch dimension) in ``/v1/plan``'s answer format
    (trajectory, plan_modes, routing, active_experts, agents, map, command, timing_ms)."""
    agents = []
    for box, label, score, motion, mscores in zip(
            outputs["agent_boxes"], outputs["agent_labels"], outputs["agent_scores"],
            outputs["agent_motion"], outputs["agent_motion_scores"]):
        x, y, _, length, width, _, s, c = (float(v) for v in box[:8])
        agents.append({"box": {"x": x, "y": y, "length": length, "width": width,
                               "yaw": math.atan2(s, c)},
                       "class_name": DET_CLASSES[int(label)], "score": float(score),
                       "motion": [{"trajectory": _pts(m), "score": float(p)}
                                  for m, p in zip(motion, mscores)]})
    maps = [{"points": _pts(p), "class_name": MAP_CLASSES[int(lab)], "score": float(sc)}
            for p, lab, sc in zip(outputs["map_polylines"], outputs["map_labels"],
                                  outputs["map_scores"])]
    return {
        "command": COMMANDS[int(command)],
        "trajectory": _pts(outputs["plan"]),
        "plan_modes": _pts(outputs["plan_modes"]),
        "routing": {"motion": dict(zip(EXPERT_NAMES, map(float, outputs["route_motion"]))),
                    "planning": dict(zip(EXPERT_NAMES, map(float, outputs["route_plan"])))},
        "active_experts": [n for n, a in zip(EXPERT_NAMES, outputs["expert_active"]) if a],
        "agents": agents, "map": maps, "timing_ms": timing_ms or {},
    }


def _text(img, text, org, scale=0.45, colour=TEXT, thick=1):
    cv2.putText(img, text, (int(org[0]), int(org[1])), FONT, scale, colour, thick, cv2.LINE_AA)


def camera_grid(images: np.ndarray) -> np.ndarray:
    """Six images in the camera order of docs/ARCHITECTURE.md §2, three per row, labelled, each resized to TILE."""
    tw, th = TILE
    grid = np.empty((2 * th, 3 * tw, 3), np.uint8)
    for k, (name, img) in enumerate(zip(CAMERA_NAMES, images)):
        tile = cv2.resize(np.ascontiguousarray(img), (tw, th), interpolation=cv2.INTER_AREA)
        cv2.rectangle(tile, (0, th - 18), (tw, th), PANEL, -1)
        _text(tile, name, (5, th - 5), 0.4, DIM)
        r, c = divmod(k, 3)
        grid[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = tile
    return grid


def bev(answer: dict, ground_truth: dict | None = None, size: int = BEV_SIZE) -> np.ndarray:
    """Top view of an answer (x forward up, y left to the left), as the viewer draws it."""
    img = np.full((size, size, 3), (16, 18, 22), np.uint8)
    s = size / SPAN
    shift = 4  # sub-pixel precision of cv2's drawing

    def px(p) -> np.ndarray:
        p = np.asarray(p, np.float64).reshape(-1, 2)
        uv = np.stack([size / 2 - p[:, 1] * s, size - (p[:, 0] + BACK) * s], -1)
        return np.round(uv * (1 << shift)).astype(np.int32)

    def line(pts, colour, width=1, alpha=1.0):
        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        if len(pts) < 2:
            return
        if alpha >= 1:
            cv2.polylines(img, [px(pts)], False, colour, width, cv2.LINE_AA, shift)
            return
        layer = img.copy()
        cv2.polylines(layer, [px(pts)], False, colour, width, cv2.LINE_AA, shift)
        cv2.addWeighted(layer, alpha, img, 1 - alpha, 0, dst=img)

    def box(b, stroke=None, fill=None, alpha=1.0):
        c, sn, l, w = math.cos(b["yaw"]), math.sin(b["yaw"]), b["length"] / 2, b["width"] / 2
        corners = [(b["x"] + a * c - d * sn, b["y"] + a * sn + d * c)
                   for a, d in ((l, w), (l, -w), (-l, -w), (-l, w))]
        if fill is not None:
            layer = img.copy()
            cv2.fillPoly(layer, [px(corners)], fill, cv2.LINE_AA, shift)
            cv2.addWeighted(layer, alpha, img, 1 - alpha, 0, dst=img)
        if stroke is not None:
            cv2.polylines(img, [px(corners)], True, stroke, 1, cv2.LINE_AA, shift)

    def dots(pts, colour, r):
        for q in px(pts):
            cv2.circle(img, (int(q[0]), int(q[1])), int(r * (1 << shift)), colour, -1, cv2.LINE_AA,
                       shift)

    for m in np.arange(-BACK + 2, SPAN + 1, 10):
        line([[m, -LATERAL], [m, LATERAL]], (35, 39, 46))
    for m in np.arange(-LATERAL, LATERAL + 1, 10):
        line([[-BACK, m], [SPAN, m]], (35, 39, 46))
    gt = ground_truth
    if gt:
        for m in gt.get("map", []):
            line(m["points"], MAP_RGB.get(m["class_name"], (136, 136, 136)), 1, 0.35)
        for b in gt.get("boxes", []):
            box(b, stroke=GTBOX)
    for m in answer.get("map") or []:
        if m["score"] >= MAP_MIN_SCORE:
            line(m["points"], MAP_RGB.get(m["class_name"], (136, 136, 136)), 2,
                 min(1.0, 0.3 + m["score"]))
    for a in answer.get("agents") or []:
        if a["score"] < AGENT_MIN_SCORE:
            continue
        box(a["box"], stroke=AGENT, fill=AGENT, alpha=0.25)
        start = [[a["box"]["x"], a["box"]["y"]]]
        best = max(a["motion"], key=lambda mo: mo["score"]) if a["motion"] else None
        for mode in a["motion"]:
            if mode is not best:
                line(start + mode["trajectory"], AGENT, 1, 0.18)
        if best is not None:
            line(start + best["trajectory"], AGENT, 2, 0.85)
    box({"x": 0.5, "y": 0.0, "length": 4.084, "width": 1.85, "yaw": 0.0}, stroke=(255, 255, 255),
        fill=EGO)
    for mode in answer.get("plan_modes") or []:
        line([[0, 0]] + list(mode), MODES, 1, 0.45)
    truth = gt.get("ego_future") if gt else None
    if truth:
        line([[0, 0]] + truth, GT, 8, 0.35)
    line([[0, 0]] + answer["trajectory"], PLAN, 3)
    dots(answer["trajectory"], PLAN, 2.5)
    if truth:
        dots(truth, GT, 3)
    _text(img, f"BEV  command {answer['command']}", (8, 16), 0.42, (200, 204, 212))
    return img


def strip(answer: dict, width: int, info: str, fps: float | None) -> np.ndarray:
    """Expert weights per head as bars (executed experts in colour), the timing, the FPS."""
    img = np.full((STRIP_H, width, 3), PANEL, np.uint8)
    active = set(answer.get("active_experts", []))
    x0, bar_w = 12, 170
    for h, head in enumerate(("motion", "planning")):
        left = x0 + h * (bar_w + 120)
        _text(img, head, (left, 18), 0.42, DIM)
        for k, e in enumerate(EXPERT_NAMES):
            w = float(answer["routing"][head].get(e, 0.0))
            y = 30 + k * 24
            _text(img, e, (left, y + 11), 0.4, TEXT if e in active else DIM)
            bx = left + 84
            cv2.rectangle(img, (bx, y), (bx + bar_w, y + 12), (42, 46, 54), -1)
            if w > 0:
                cv2.rectangle(img, (bx, y), (bx + int(round(bar_w * w)), y + 12), EXPERT_RGB[e], -1)
            _text(img, f"{w:.2f}", (bx + bar_w + 6, y + 11), 0.4)
    tx = x0 + 2 * (bar_w + 120) + 20
    t = answer.get("timing_ms") or {}
    _text(img, info, (tx, 22), 0.5, TEXT)
    _text(img, "executed: " + ", ".join(answer.get("active_experts", [])), (tx, 48), 0.42)
    timing = "   ".join(f"{k} {v:.1f} ms" for k, v in t.items())
    _text(img, timing, (tx, 74), 0.42, DIM)
    if fps is not None:
        _text(img, f"FPS {fps:.1f}", (tx, 100), 0.42, DIM)
    return img


def frame_panel(images: np.ndarray, answer: dict, ground_truth: dict | None = None,
                info: str = "", fps: float | None = None) -> np.ndarray:
    """The whole picture: cameras | BEV over the weights/timing strip, RGB uint8, both sides
    multiples of 16 (H.264 macroblocks)."""
    grid = camera_grid(images)
    top = np.concatenate([grid, bev(answer, ground_truth, size=grid.shape[0])], 1)
    pic = np.concatenate([top, strip(answer, top.shape[1], info, fps)], 0)
    h, w = pic.shape[:2]
    out = np.full((-(-h // 16) * 16, -(-w // 16) * 16, 3), BG, np.uint8)
    out[:h, :w] = pic
    return out
