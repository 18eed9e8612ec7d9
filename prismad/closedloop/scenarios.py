"""NeuroNCAP-style safety-critical scenarios in the synthetic world.

Three categories (NeuroNCAP's): **stationary** (a car standing in the ego lane), **frontal**
(an oncoming car in the ego lane) and **side** (a car crossing from the right through the
junction the ego drives across). A :class:`BaseScene` fixes a held-out scene (``test``
split), the hand-over sample and the nominal meeting distance; each run jitters the target
laterally, longitudinally and in yaw, and the start time by up to one sample (0.5 s), from a
seeded generator (:func:`draw_scenario`). A jitter whose no-reaction run does not hit the
target first is re-drawn (the runner does that: :func:`prismad.closedloop.runner.prepare_runs`).

The base scenes were picked once by :func:`prismad.closedloop.runner.screen_base_scenes` — a fixed rule on the
scene alone, never on any planner's behaviour: the first ``test`` scenes whose nominal
no-reaction run hits the target with the ego at >= 4 m/s (not waiting at a light), 2.5-6 s
after the hand-over (so a planner has at least 1.5 s after the two priming steps), with the
ego doing >= 6 m/s at the hand-over and no other actor hit first; side scenes also need a
junction the route crosses straight, 15-60 m ahead. ``prismad closed-loop --list-scenes`` prints them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

CATEGORIES = ("stationary", "frontal", "side")
STEP_S = 0.5  # the planner is called every 0.5 s
PRIMING_STEPS = 2  # the first two steps replay the logged ego
SUBSTEPS = 10  # collision checks per step (every 0.05 s)
DURATION_S = 8.0  # scenario length
SPLIT = "test"
TARGET_SPEED = {"stationary": 0.0, "frontal": 8.0, "side": 7.0}
MEET_TIME_S = 4.0  # nominal meeting distance = ego speed at hand-over x this, 25-55 m
# jitter half-ranges per category: lateral (m), longitudinal (m), yaw (rad), start (samples)
JITTER = {
    "stationary": (0.5, 3.0, 0.3, 1),
    "frontal": (0.5, 3.0, 0.03, 1),
    "side": (1.0, 2.0, 0.15, 1),
}


@dataclass(frozen=True)
class BaseScene:
    category: str
    scene: int  # index in the split
    start_sample: int  # hand-over sample (2 Hz) of the nominal run
    distance: float  # meeting distance along the route, metres
    split: str = SPLIT

    @property
    def name(self) -> str:
        return f"{self.split}-{self.scene:04d}"


@dataclass(frozen=True)
class Scenario:
    """One jittered run of a base scene."""

    category: str
    scene: int
    split: str
    start_sample: int
    distance: float
    lateral: float
    longitudinal: float
    yaw: float
    speed: float
    run: int
    attempt: int
    duration: float = DURATION_S

    @property
    def scene_name(self) -> str:
        return f"{self.split}-{self.scene:04d}"

    @property
    def target_seed(self) -> int:
        """Seed of the target's size and colour (the same car in every run of a scene)."""
        return int(np.random.SeedSequence([self.scene, CATEGORIES.index(self.category)]).generate_state(1)[0])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["scene_name"] = self.scene_name
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Scenario":
        keys = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in keys})


# Produced by ``runner.screen_base_scenes(category, 5, exclude=<the scenes of the categories before>)``
# in the order stationary, side, frontal (side scenes are the rarest; no scene serves two
# categories); fixed so that every run of the benchmark uses the same scenes.
BASE_SCENES: dict[str, list[BaseScene]] = {
    "stationary": [BaseScene("stationary", 4, 2, 43.7), BaseScene("stationary", 6, 2, 42.9),
                   BaseScene("stationary", 8, 2, 37.7), BaseScene("stationary", 11, 2, 31.0),
                   BaseScene("stationary", 21, 2, 28.6)],
    "frontal": [BaseScene("frontal", 25, 2, 40.7), BaseScene("frontal", 29, 2, 25.0),
                BaseScene("frontal", 35, 2, 25.7), BaseScene("frontal", 36, 2, 40.2),
                BaseScene("frontal", 46, 2, 35.3)],
    "side": [BaseScene("side", 45, 2, 42.7), BaseScene("side", 91, 2, 31.5),
             BaseScene("side", 113, 2, 38.0), BaseScene("side", 178, 2, 31.3),
             BaseScene("side", 197, 2, 33.1)],
}


def nominal(base: BaseScene) -> Scenario:
    return Scenario(base.category, base.scene, base.split, base.start_sample, base.distance,
                    0.0, 0.0, 0.0, TARGET_SPEED[base.category], run=-1, attempt=0)


def draw_scenario(base: BaseScene, seed: int, run: int, attempt: int) -> Scenario:
    """The jittered scenario of run ``run`` (re-draw ``attempt``) of ``base``, from ``seed``."""
    cat = CATEGORIES.index(base.category)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), cat, base.scene, run, attempt]))
    lat, lon, yaw, start = JITTER[base.category]
    return Scenario(
        category=base.category, scene=base.scene, split=base.split,
        start_sample=max(0, base.start_sample + int(rng.integers(-start, start + 1))),
        distance=base.distance, lateral=float(rng.uniform(-lat, lat)),
        longitudinal=float(rng.uniform(-lon, lon)), yaw=float(rng.uniform(-yaw, yaw)),
        speed=TARGET_SPEED[base.category], run=run, attempt=attempt)


def base_scenes(categories, per_category: int | None = None) -> list[BaseScene]:
    out = []
    for cat in categories:
        if cat not in CATEGORIES:
            raise ValueError(f"unknown scenario category {cat!r}: use {', '.join(CATEGORIES)}")
        scenes = BASE_SCENES[cat]
        if per_category is not None:
            if per_category > len(scenes):
                raise ValueError(f"{cat}: {len(scenes)} base scenes available, asked for {per_category}")
            scenes = scenes[:per_category]
        out.extend(scenes)
    return out


def describe(base: BaseScene) -> str:
    return (f"{base.category:10s} {base.name}  start sample {base.start_sample}  "
            f"meeting {base.distance:.1f} m ahead, target {TARGET_SPEED[base.category]:.0f} m/s")


__all__ = ["CATEGORIES", "BaseScene", "Scenario", "BASE_SCENES", "draw_scenario", "nominal",
           "base_scenes", "describe", "STEP_S", "PRIMING_STEPS", "SUBSTEPS",
           "DURATION_S"]
