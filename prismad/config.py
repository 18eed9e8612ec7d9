"""Typed model configuration: one dataclass tree, JSON round-trip, named presets.

Presets:
- ``paper``: the paper's scale (ResNet-50 + FPN, 704x256, 900/100 anchors, 256-d,
  SparseDrive's layer sizes).
- ``tiny``: a narrow model that trains on a laptop CPU in minutes (the embedded default).
- ``xs``: an extra-small model that keeps the test-suite fast.

Beside each model preset a training preset of the same name (:class:`TrainConfig`: learning
rate, epochs per stage, lanes). A model config JSON names its training preset in a top-level
``"training"`` key (``configs/tiny_no_ego_status.json``: ``"tiny"``); without one, the preset
of its ``name`` when that is a preset, else ``paper``'s (:func:`get_train_config`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

NUM_CAMERAS = 6
CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
DET_CLASSES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
MAP_CLASSES = ("divider", "ped_crossing", "boundary")
EXPERT_NAMES = ("interaction", "geometry", "intent")
INTERACTION = EXPERT_NAMES.index("interaction")
# Command vocabulary (nuScenes / SparseDrive / NeuroNCAP order).
COMMANDS = ("right", "left", "straight")
EGO_STATUS_DIM = 10
# the ego's motion over one frame interval, from ego2world (prismad/model/partition.py
# ego_motion_from): velocity x, y (m/s), yaw rate (sine per second), a previous frame exists
EGO_MOTION_DIM = 4
# The ego vehicle's bicycle model (steering = atan(WHEELBASE * yaw rate / speed)): the synthetic
# world, the nuScenes converter, the closed-loop controller and the NeuroNCAP adapter share it.
WHEELBASE = 2.588  # metres
# below this speed a yaw rate says nothing about the steering (a car turning on the spot)
MIN_STEER_SPEED = 1.0  # m/s


def steering_from_yaw_rate(yaw_rate: float, speed: float) -> float:
    """The bicycle model's road-wheel angle (rad) for a yaw rate (rad/s) at a forward speed
    (m/s); 0 below ``MIN_STEER_SPEED``. The ego status of sources without a steering signal
    (nuScenes poses, NeuroNCAP's CAN bus) comes from here."""
    return math.atan(WHEELBASE * yaw_rate / speed) if abs(speed) >= MIN_STEER_SPEED else 0.0


BOX_DIM = 11  # x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy, vz


class RoutingError(ValueError):
    """A routing input that breaks docs/ARCHITECTURE.md §1: ``field`` (``top_k`` or
    ``expert_mask``) and ``reason``; its message is ``"{field} {reason}"``."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field} {reason}")
        self.field, self.reason = field, reason


def check_routing(top_k=None, expert_mask=None) -> None:
    """The routing rules of docs/ARCHITECTURE.md §1, the one place they are written: K is 1, 2
    or 3; an expert mask allows some expert and keeps the interaction expert.

    ``top_k``: one K or one per row [B]; ``expert_mask``: [3] or [B, 3] (names in
    ``EXPERT_NAMES`` order); either may be None (not checked). Array-likes (numpy, lists, CPU
    tensors). Raises :class:`RoutingError` naming the field, and the row in a batch of more
    than one. The model, ``interface.validate_batch``, the ``/v1`` schema and
    ``ModelConfig.validate`` all call it.
    """
    import numpy as np

    def where(bad):  # (row, " (row r)") of the first bad row; no row for a single one
        rows = np.flatnonzero(bad)
        if not rows.size:
            return None, ""
        return int(rows[0]), (f" (row {int(rows[0])})" if bad.size > 1 else "")

    if top_k is not None:
        k = np.atleast_1d(np.asarray(top_k))
        row, at = where((k < 1) | (k > 3))
        if row is not None:
            got = f" (row {row}: {k[row]})" if at else f" (got {k[row]})"
            raise RoutingError("top_k", f"must be 1, 2 or 3{got}")
    if expert_mask is not None:
        mask = np.asarray(expert_mask, bool).reshape(-1, len(EXPERT_NAMES))
        row, at = where(~mask.any(1))
        if row is not None:
            raise RoutingError("expert_mask", f"allows no expert{at}")
        row, at = where(~mask[:, INTERACTION])
        if row is not None:
            raise RoutingError("expert_mask", f"must keep the interaction expert{at}")


@dataclass
class BackboneConfig:
    block: str = "bottleneck"  # "basic" (ResNet-18/34) or "bottleneck" (ResNet-50/101)
    layers: tuple[int, ...] = (3, 4, 6, 3)
    base_width: int = 64  # channels of the stem; torchvision's ResNets use 64
    frozen_stages: int = -1  # stages kept frozen (-1: none); ImageNet-initialised users pick 1


@dataclass
class NeckConfig:
    out_channels: int = 256
    num_levels: int = 4  # FPN levels, strides 4, 8, 16, 32


@dataclass
class DetectionConfig:
    num_anchors: int = 900
    num_temporal: int = 600
    num_layers: int = 6  # the first one is single-frame (no temporal attention)
    num_learnable_points: int = 6  # plus 7 fixed key points per box
    decouple_attn: bool = True  # SparseDrive: concatenated positions, 2x-wide attention
    ffn_dims: int = 1024
    confidence_decay: float = 0.6
    range_xy: float = 55.0  # anchors/boxes live in [-range, range] metres


@dataclass
class MapConfig:
    num_anchors: int = 100
    num_temporal: int = 33
    num_layers: int = 6
    num_points: int = 20
    fix_heights: tuple[float, ...] = (0.0, 0.5, -0.5, 1.0, -1.0)
    # SparseDrive: each polyline point x each height x this many learnable xy offsets
    # (0: the fixed points themselves)
    num_learnable_points: int = 3
    decouple_attn: bool = False
    ffn_dims: int = 1024
    confidence_decay: float = 0.6
    range_x: float = 30.0  # SparseDrive's map range: 60 m x 30 m around the ego
    range_y: float = 15.0


@dataclass
class DiffusionConfig:
    """The truncated-diffusion plan decoder (``planner.kind = "diffusion"``, DiffusionDrive).

    Plan modes start from the shared k-means plan anchors in normalised coordinates
    ((xy - norm_center) / norm_scale, clamped to [-1, 1]). Training noises them to a timestep
    below ``trunc_steps`` of a ``train_timesteps`` scaled-linear schedule (truncated: a small
    share of the schedule, so denoising starts near the anchors) and the cascade decoder
    predicts the clean plan (DDIM ``prediction_type = sample``). Inference noises the anchors
    to ``infer_timesteps[0]`` with one fixed noise sample (from ``seed``; the same for every
    expert, row and frame, so mode i means the same everywhere and a frame always gives the
    same plan) and takes one deterministic DDIM step per entry of ``infer_timesteps``.
    """

    train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012
    trunc_steps: int = 50  # training timesteps 0 .. trunc_steps - 1 (5 % of the schedule)
    infer_timesteps: tuple[int, ...] = (10, 0)  # 2 DDIM steps (DiffusionDrive's roll-out)
    cascade_layers: int = 2  # decoder layers per denoising step, each refining the last
    seed: int = 0  # of the inference noise sample (a buffer of the model)
    norm_center: tuple[float, ...] = (24.0, 0.0)  # metres, ego frame (x forward, y left)
    norm_scale: tuple[float, ...] = (26.0, 20.0)


PLANNER_KINDS = ("anchor", "diffusion")


@dataclass
class PlannerConfig:
    """One motion-planning expert (all three share this architecture)."""

    num_layers: int = 3
    num_agents: int = 50  # motion queries for the top-A detected agents
    queue_length: int = 4  # past frames of agent/ego features kept for temporal attention
    # frame intervals of the ego's own motion (from ego2world, the last one included) that the
    # partition adds to the ego token explicitly (0-16); 0: only the last one, through the ego
    # encoder (docs/ARCHITECTURE.md, "Ego motion history")
    ego_motion_history: int = 0
    k_interaction: int = 50  # top-k detection tokens for the interaction expert
    k_geometry: int = 10  # top-k map tokens for the geometry expert
    motion_modes: int = 6
    motion_steps: int = 12
    plan_modes: int = 6
    plan_steps: int = 6
    num_commands: int = 3
    decouple_attn: bool = True
    ffn_dims: int = 512
    # plan decoder: "anchor" (SparseDrive: offsets from the k-means anchors) or "diffusion"
    # (DiffusionDrive: truncated diffusion from the same anchors, settings in ``diffusion``)
    kind: str = "anchor"
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    # inference only: retime the output plan to stop short of a confident agent's predicted
    # path (prismad/model/collision_check.py; docs/ARCHITECTURE.md, "Collision-aware plan check")
    collision_check: bool = False
    collision_check_score: float = 0.3  # detection score an agent needs to count


@dataclass
class RouterConfig:
    num_layers: int = 1
    hidden_dims: int = 256
    noisy_gating: bool = True


@dataclass
class ModelConfig:
    name: str = "paper"
    image_height: int = 256
    image_width: int = 704
    num_cameras: int = NUM_CAMERAS
    embed_dims: int = 256
    num_heads: int = 8
    use_ego_status: bool = False
    default_top_k: int = 3
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    neck: NeckConfig = field(default_factory=NeckConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    map: MapConfig = field(default_factory=MapConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    router: RouterConfig = field(default_factory=RouterConfig)

    # -- derived sizes -----------------------------------------------------------------
    @property
    def num_det_classes(self) -> int:
        return len(DET_CLASSES)

    @property
    def ego_motion_rows(self) -> int:
        """Frame intervals of ego motion the temporal state keeps (at least the last one)."""
        return max(self.planner.ego_motion_history, 1)

    @property
    def num_map_classes(self) -> int:
        return len(MAP_CLASSES)

    @property
    def num_experts(self) -> int:
        return len(EXPERT_NAMES)

    @property
    def num_map_out(self) -> int:
        """Map polylines returned per frame (top-M by score)."""
        return min(self.map.num_anchors, 50)

    def validate(self) -> "ModelConfig":
        if self.embed_dims % self.num_heads:
            raise ValueError("embed_dims must be divisible by num_heads")
        if not 0 < self.detection.num_temporal < self.detection.num_anchors:
            raise ValueError("detection.num_temporal must be in (0, num_anchors)")
        if not 0 < self.map.num_temporal < self.map.num_anchors:
            raise ValueError("map.num_temporal must be in (0, num_anchors)")
        if not 0 <= self.planner.ego_motion_history <= 16:
            raise ValueError("planner.ego_motion_history must be in [0, 16]")
        if self.planner.num_agents > self.detection.num_anchors:
            raise ValueError("planner.num_agents must not exceed detection.num_anchors")
        if self.planner.k_interaction > self.detection.num_anchors:
            raise ValueError("planner.k_interaction must not exceed detection.num_anchors")
        if self.planner.k_geometry > self.map.num_anchors:
            raise ValueError("planner.k_geometry must not exceed map.num_anchors")
        try:
            check_routing(top_k=self.default_top_k)
        except RoutingError as exc:
            raise ValueError(f"default_top_k {exc.reason}") from None
        if self.backbone.block not in ("basic", "bottleneck"):
            raise ValueError("backbone.block must be 'basic' or 'bottleneck'")
        if self.neck.num_levels < 1 or self.neck.num_levels > 4:
            raise ValueError("neck.num_levels must be 1..4")
        if self.planner.kind not in PLANNER_KINDS:
            raise ValueError(f"planner.kind must be one of {PLANNER_KINDS}, got {self.planner.kind!r}")
        dc = self.planner.diffusion
        if not 0 < dc.trunc_steps <= dc.train_timesteps:
            raise ValueError("planner.diffusion.trunc_steps must be in (0, train_timesteps]")
        ts = list(dc.infer_timesteps)
        if not ts or any(not 0 <= t < dc.trunc_steps for t in ts) or any(a <= b for a, b in zip(ts, ts[1:])):
            raise ValueError("planner.diffusion.infer_timesteps must be decreasing, in [0, trunc_steps)")
        if not 0 < dc.beta_start < dc.beta_end < 1:
            raise ValueError("planner.diffusion needs 0 < beta_start < beta_end < 1")
        if dc.cascade_layers < 1:
            raise ValueError("planner.diffusion.cascade_layers must be at least 1")
        if len(dc.norm_center) != 2 or len(dc.norm_scale) != 2 or min(dc.norm_scale) <= 0:
            raise ValueError("planner.diffusion.norm_center / norm_scale: two values, scales > 0")
        return self

    # -- JSON round-trip ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        # a config file's "training" key names its training preset (get_train_config)
        if isinstance(data, dict):
            data = {k: v for k, v in data.items() if k != TRAINING_KEY}
        return _from_dict(cls, data).validate()

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        return cls.from_dict(json.loads(text))


def _from_dict(cls, data: dict[str, Any]):
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        f = known[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[name] = _from_dict(type(default), value)
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


TRAINING_KEY = "training"


@dataclass
class TrainConfig:
    """The training schedule of a model preset: AdamW learning rate, epochs of stages 1-3 and
    lanes (scenes advanced in parallel). ``prismad train`` flags override it; the values a run
    used are stored in each stage's ``meta.json`` (``train_config``)."""

    name: str = "paper"
    lr: float = 1e-4
    epochs: tuple[int, ...] = (24, 24, 5)
    lanes: int = 8

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        tc = _from_dict(cls, data)
        if len(tc.epochs) != 3:
            raise ValueError("TrainConfig.epochs: one value per stage (3)")
        return tc


# (tiny: the schedule the shipped checkpoints' perception was trained with)
TRAIN_PRESETS = {
    "paper": TrainConfig(),
    "tiny": TrainConfig(name="tiny", lr=1e-3, epochs=(3, 1, 1), lanes=32),
    "xs": TrainConfig(name="xs", lr=1e-3, epochs=(3, 1, 1), lanes=32),
}


def get_train_config(name_or_path: str | Path) -> TrainConfig:
    """The training preset of a model config: a preset's own by name; for a config .json the
    preset its ``"training"`` key names, else that of its ``name`` when it is a preset, else
    ``paper``'s."""
    key = str(name_or_path)
    if key not in PRESETS:
        path = Path(key)
        if not (path.suffix == ".json" and path.is_file()):
            raise ValueError(f"unknown config {key!r}: use one of {sorted(PRESETS)} or a config .json file")
        data = json.loads(path.read_text())
        key = data.get(TRAINING_KEY, data.get("name") if data.get("name") in TRAIN_PRESETS else "paper")
        if key not in TRAIN_PRESETS:
            raise ValueError(f"{path}: training preset {key!r} is not one of {sorted(TRAIN_PRESETS)}")
    return dataclasses.replace(TRAIN_PRESETS[key])


def _paper() -> ModelConfig:
    return ModelConfig(name="paper")


def _tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        image_height=96,
        image_width=256,
        embed_dims=64,
        num_heads=4,
        use_ego_status=True,
        backbone=BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=16),
        neck=NeckConfig(out_channels=64, num_levels=3),
        detection=DetectionConfig(num_anchors=64, num_temporal=32, num_layers=2,
                                  num_learnable_points=2, ffn_dims=128, range_xy=40.0),
        map=MapConfig(num_anchors=24, num_temporal=8, num_layers=2, fix_heights=(0.0,),
                      num_learnable_points=0, ffn_dims=128),
        # one plan mode per command: at this data scale choosing among six modes cost twice the
        # L2 of regressing one (docs/ARCHITECTURE.md, "Plan modes of the tiny config")
        planner=PlannerConfig(num_layers=2, num_agents=12, queue_length=2,
                              k_interaction=16, k_geometry=8, ffn_dims=128, plan_modes=1),
        router=RouterConfig(hidden_dims=64),
    )


def _xs() -> ModelConfig:
    return ModelConfig(
        name="xs",
        image_height=32,
        image_width=64,
        embed_dims=32,
        num_heads=2,
        use_ego_status=True,
        backbone=BackboneConfig(block="basic", layers=(1, 1, 1, 1), base_width=8),
        neck=NeckConfig(out_channels=32, num_levels=2),
        detection=DetectionConfig(num_anchors=16, num_temporal=8, num_layers=2,
                                  num_learnable_points=1, ffn_dims=32, range_xy=40.0),
        map=MapConfig(num_anchors=8, num_temporal=4, num_layers=2, num_points=20,
                      fix_heights=(0.0,), num_learnable_points=0, ffn_dims=32),
        planner=PlannerConfig(num_layers=1, num_agents=4, queue_length=2,
                              k_interaction=6, k_geometry=4, ffn_dims=32),
        router=RouterConfig(hidden_dims=32),
    )


PRESETS = {"paper": _paper, "tiny": _tiny, "xs": _xs}


def get_config(name_or_path: str | Path) -> ModelConfig:
    """A preset by name, or a JSON file written by :meth:`ModelConfig.to_json`."""
    key = str(name_or_path)
    if key in PRESETS:
        return PRESETS[key]().validate()
    path = Path(key)
    if path.suffix == ".json" and path.is_file():
        return ModelConfig.from_json(path.read_text())
    raise ValueError(f"unknown config {key!r}: use one of {sorted(PRESETS)} or a config .json file")
