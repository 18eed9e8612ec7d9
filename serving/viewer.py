"""The live viewer: ``GET /viewer`` and the synthetic scenes it plays, ``POST /v1/demo/frames``.

The page is three plain files in ``serving/static`` (HTML, JS, CSS; no build step, nothing
fetched from elsewhere: its Content-Security-Policy allows this server only). It plays a
sequence through this server's own ``/v1`` API: frames come from ``POST /v1/demo/frames`` (a
scene of the embedded synthetic world, rendered here) or from the user's files, and each goes
to ``POST /v1/plan`` like any client's frame. The page itself holds no data; every request it
makes carries the API key the user typed in (``Authorization: Bearer``), so with
``--api-key-file`` the viewer shows nothing without a key. ``--no-viewer`` removes both routes.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import cv2
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from prismad.config import CAMERA_NAMES
from serving.deps import authenticate, get_service, log_field, read_body
from serving.errors import InvalidFrame, NotFound, Overloaded, ServingError
from serving.frames import describe_validation, loads_json
from serving.schemas import ErrorResponse

STATIC = Path(__file__).resolve().parent / "static"
_ASSETS = {"viewer.js": "text/javascript; charset=utf-8", "viewer.css": "text/css; charset=utf-8"}
# The page may talk to this server only: no CDN, no inline script, images from data:/blob: URLs
# (the frames it shows) and this origin.
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
       "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_HEADERS = {"Content-Security-Policy": CSP, "Cache-Control": "no-cache",
            "X-Content-Type-Options": "nosniff"}

MAX_FRAMES_PER_REQUEST = 8  # frames in one /v1/demo/frames answer
MAX_SCENE_INDEX = 9999
SCENES_PER_SPLIT = {"turning": 17}  # the turning split is a fixed list; others are seed ranges
MAX_RENDERS_IN_FLIGHT = 2  # scene simulations / renderings at once (503 beyond)
SCENES_CACHED = 3  # simulated scenes kept (a scene costs ~1.5 s to simulate, a frame ~20 ms)
BODY_LIMIT = 4096

page_router = APIRouter(tags=["viewer"])
api_router = APIRouter(prefix="/v1", tags=["viewer"])


# -- the page ------------------------------------------------------------------------------
@page_router.get("/viewer", include_in_schema=False)
async def viewer_page() -> FileResponse:
    return FileResponse(STATIC / "viewer.html", media_type="text/html; charset=utf-8",
                        headers=_HEADERS)


@page_router.get("/viewer/{name}", include_in_schema=False)
async def viewer_asset(name: str) -> FileResponse:
    if name not in _ASSETS:  # a fixed list: no path from the request reaches the file system
        raise NotFound(f"no viewer file {name!r}")
    return FileResponse(STATIC / name, media_type=_ASSETS[name], headers=_HEADERS)


# -- synthetic frames ----------------------------------------------------------------------
class DemoRequest(BaseModel):
    """Which frames of which synthetic scene, at which image width."""

    model_config = ConfigDict(extra="forbid")

    split: Literal["val", "test", "turning", "train"] = Field(
        "val", description="split of the embedded world (disjoint seed ranges)")
    scene: int = Field(0, ge=0, le=MAX_SCENE_INDEX, description="scene index in the split "
                       "(turning: 0..16)")
    start: int = Field(0, ge=0, le=39, description="first frame (a scene has 40, 0.5 s apart)")
    count: int = Field(4, ge=1, le=MAX_FRAMES_PER_REQUEST, description="frames to return "
                       "(fewer at the scene's end)")
    width: int = Field(480, ge=160, le=960, description="image width in pixels (16:9)")
    jpeg_quality: int = Field(90, ge=50, le=100)


class DemoFrame(BaseModel):
    index: int = Field(description="frame within the scene")
    meta: dict = Field(description="FrameMeta fields to send with the frame to /v1/plan "
                       "(command, timestamp_us, ego2world, ego_status, calibration)")
    images: dict[str, str] = Field(description="camera name -> base64 JPEG, camera order (docs/ARCHITECTURE.md §2)")
    ground_truth: dict = Field(description="ego frame: ego_future [[x, y]], boxes, map, "
                               "must_slow, hazard, turning, speed")


class DemoFrames(BaseModel):
    split: str
    scene: int
    seed: int
    frames_in_scene: int
    width: int
    height: int
    cameras: list[str]
    frames: list[DemoFrame]


class DemoSource:
    """Simulated scenes (a small LRU) and a bound on the renderings running at once."""

    def __init__(self, cached: int = SCENES_CACHED, max_in_flight: int = MAX_RENDERS_IN_FLIGHT):
        self.cached, self.max_in_flight = cached, max_in_flight
        self._scenes: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self._scene_locks: dict = {}
        self.in_flight = 0  # event loop only

    def scene(self, split: str, index: int, width: int):
        from prismad.data.playback import SceneFrames

        key = (split, index, width)
        with self._lock:
            if key in self._scenes:
                self._scenes.move_to_end(key)
                return self._scenes[key]
            lock = self._scene_locks.setdefault(key, threading.Lock())
        with lock:  # one simulation per scene, however many requests ask for it
            with self._lock:
                if key in self._scenes:
                    return self._scenes[key]
            frames = SceneFrames(split, index, width)
            with self._lock:
                self._scenes[key] = frames
                self._scene_locks.pop(key, None)
                while len(self._scenes) > self.cached:
                    self._scenes.popitem(last=False)
            return frames

    def render(self, req: DemoRequest) -> DemoFrames:
        src = self.scene(req.split, req.scene, req.width)
        frames = []
        for i in range(req.start, min(req.start + req.count, len(src))):
            f = src.frame(i)
            images = {}
            for name, img in zip(CAMERA_NAMES, f.images):
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, req.jpeg_quality])
                if not ok:
                    raise ServingError("JPEG encoding failed")
                images[name] = base64.b64encode(buf.tobytes()).decode("ascii")
            frames.append(DemoFrame(index=f.index, meta=f.meta, images=images,
                                    ground_truth=f.ground_truth))
        return DemoFrames(split=req.split, scene=req.scene, seed=src.seed,
                          frames_in_scene=len(src), width=src.width, height=src.height,
                          cameras=list(CAMERA_NAMES), frames=frames)


_DEMO_ERRORS = {code: {"model": ErrorResponse, "description": text} for code, text in {
    400: "malformed JSON", 401: "missing or invalid API key", 413: "body over 4 KiB",
    422: "invalid field (named in detail)", 503: "too many renderings at once (Retry-After)",
}.items()}


@api_router.post(
    "/demo/frames", response_model=DemoFrames, responses=_DEMO_ERRORS,
    summary="Frames of a synthetic scene, rendered by the server (for the viewer)",
    openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
        "schema": DemoRequest.model_json_schema()}}}})
async def demo_frames(request: Request, _: str = Depends(authenticate)) -> DemoFrames:
    body = await read_body(request, BODY_LIMIT)
    doc = loads_json(body) if body.strip() else {}
    try:
        req = DemoRequest.model_validate(doc)
    except ValidationError as exc:
        raise InvalidFrame(describe_validation(exc)) from None
    if req.scene >= SCENES_PER_SPLIT.get(req.split, MAX_SCENE_INDEX + 1):
        raise InvalidFrame(f"scene: the {req.split} split has scenes 0.."
                           f"{SCENES_PER_SPLIT[req.split] - 1}")
    source: DemoSource = request.app.state.viewer_source
    if source.in_flight >= source.max_in_flight:
        raise Overloaded(f"the server is rendering {source.in_flight} synthetic scenes "
                         "already; retry shortly")
    log_field(request, "scene", f"{req.split}/{req.scene}/{req.start}+{req.count}")
    source.in_flight += 1
    try:
        return await get_service(request).run_blocking(source.render, req)
    finally:
        source.in_flight -= 1


def add_viewer(app: FastAPI) -> None:
    """Mount the page and its synthetic-frame endpoint on ``app``."""
    app.state.viewer_source = DemoSource()
    app.include_router(page_router)
    app.include_router(api_router)
