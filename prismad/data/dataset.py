"""PyTorch datasets of the synthetic world, its on-disk cache, and sequence samplers.

One sample is one frame: the model inputs of docs/ARCHITECTURE.md §4 (without the batch dimension) plus
targets. Inputs: ``images`` uint8 [6, H, W, 3], ``ego2img`` float32 [6, 4, 4], ``command``
int64 [], ``ego_status`` float32 [10], ``ego2world`` float32 [4, 4], ``dt`` float32 []
(0 on a sequence's first frame). Bookkeeping: ``scene_index``, ``frame_index`` int64 [],
``is_first`` bool [], ``timestamp`` int64 [] (microseconds). Targets (padded, with masks):
``gt_boxes`` [NMAX, 11] in the model's anchor encoding (x, y, z, log l, log w, log h, sin yaw,
cos yaw, vx, vy, vz), ``gt_labels`` [NMAX] (-1 pad), ``gt_instance_ids`` [NMAX] (-1 pad),
``gt_agent_future`` [NMAX, 12, 2] (absolute positions in the current ego frame),
``gt_agent_future_yaw`` [NMAX, 12], ``gt_agent_future_mask`` [NMAX, 12], ``gt_map_polylines``
[MMAX, 20, 2], ``gt_map_labels`` [MMAX] (-1 pad), ``gt_ego_future`` [6, 2],
``gt_ego_future_yaw`` [6], ``gt_ego_future_mask`` [6], ``gt_ego_status`` [10]; evaluation
subset flags ``must_slow``, ``hazard`` and ``turning`` (bool []; see
:func:`prismad.data.groundtruth.hazard_for_agent`).
Future collision boxes of agent n at step t are (gt_agent_future[n, t], exp(gt_boxes[n, 3:5]),
gt_agent_future_yaw[n, t]).

Temporal training: :class:`SceneBatchSampler` runs B scenes in parallel lanes (batch row r is
always lane r, advancing one frame per batch). A consumer carries the model state per row and
treats a row whose ``is_first`` is True as a new sequence (``state_valid = ~is_first``). All
scenes have the same length, so lanes switch scenes together; the last group of an epoch can
be smaller (rows 0..b-1 keep their lanes; slice the carried state to the batch size).
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from prismad.config import BOX_DIM, ModelConfig
from prismad.errors import replace_atomically
from prismad.data.groundtruth import frame_ground_truth
from prismad.data.render import SceneCamera
from prismad.data.world import SCENE_SAMPLES, TURNING_SCENES, ego_reaction_seconds, load_split_scene

NMAX = 96  # boxes per frame kept (nearest first)
MMAX = 64  # map polylines per frame kept (nearest first)
CACHE_VERSION = 3  # 3: causal ego status, hazards in the traffic, the hazard flag

INPUT_KEYS = ("images", "ego2img", "command", "ego_status", "ego2world", "dt")


def encode_boxes(boxes: np.ndarray) -> np.ndarray:
    """(N, 9) x, y, z, l, w, h, yaw, vx, vy -> (N, 11) anchor encoding of docs/ARCHITECTURE.md §1."""
    out = np.zeros((len(boxes), BOX_DIM), np.float32)
    out[:, 0:3] = boxes[:, 0:3]
    out[:, 3:6] = np.log(np.maximum(boxes[:, 3:6], 1e-3))
    out[:, 6] = np.sin(boxes[:, 6])
    out[:, 7] = np.cos(boxes[:, 6])
    out[:, 8:10] = boxes[:, 7:9]
    return out


def frame_targets(gt: dict, nmax: int = NMAX, mmax: int = MMAX) -> dict[str, np.ndarray]:
    """Padded fixed-size targets from :func:`frame_ground_truth` output."""
    n = len(gt["boxes"])
    order = np.argsort(np.hypot(gt["boxes"][:, 0], gt["boxes"][:, 1]))[:nmax] if n else np.zeros(0, int)
    k = len(order)
    t = {
        "gt_boxes": np.zeros((nmax, BOX_DIM), np.float32),
        "gt_labels": np.full(nmax, -1, np.int64),
        "gt_instance_ids": np.full(nmax, -1, np.int64),
        "gt_visible_px": np.zeros(nmax, np.int32),
        "gt_agent_future": np.zeros((nmax, 12, 2), np.float32),
        "gt_agent_future_yaw": np.zeros((nmax, 12), np.float32),
        "gt_agent_future_mask": np.zeros((nmax, 12), bool),
        "gt_map_polylines": np.zeros((mmax, 20, 2), np.float32),
        "gt_map_labels": np.full(mmax, -1, np.int64),
    }
    if k:
        t["gt_boxes"][:k] = encode_boxes(gt["boxes"][order])
        t["gt_labels"][:k] = gt["labels"][order]
        t["gt_instance_ids"][:k] = gt["instance_ids"][order]
        # pixels of the box seen in the six views (docs/ARCHITECTURE.md, "Observed boxes");
        # without a count (a caller that did not render) every box counts as observed
        vis = gt.get("visible_px")
        t["gt_visible_px"][:k] = 1 if vis is None else np.asarray(vis)[order]
        t["gt_agent_future"][:k] = gt["agent_future"][order]
        t["gt_agent_future_yaw"][:k] = gt["agent_future_yaw"][order]
        t["gt_agent_future_mask"][:k] = gt["agent_future_mask"][order]
    m = len(gt["map_polylines"])
    if m:
        dist = np.abs(gt["map_polylines"]).max(-1).min(-1)
        morder = np.argsort(dist, kind="stable")[:mmax]
        t["gt_map_polylines"][:len(morder)] = gt["map_polylines"][morder]
        t["gt_map_labels"][:len(morder)] = gt["map_labels"][morder]
    t["gt_ego_future"] = gt["ego_future"].astype(np.float32)
    t["gt_ego_future_yaw"] = gt["ego_future_yaw"].astype(np.float32)
    t["gt_ego_future_mask"] = gt["ego_future_mask"].astype(bool)
    t["gt_ego_status"] = gt["ego_status"].astype(np.float32)
    # evaluation subsets (docs/ARCHITECTURE.md §3 figures are also reported on these frames)
    t["must_slow"] = np.bool_(gt["must_slow"])
    t["hazard"] = np.bool_(gt.get("hazard", False))  # nuScenes: no manoeuvre labels, never
    t["turning"] = np.bool_(gt["turning"])
    return t


def frame_inputs(gt: dict, images: np.ndarray, ego2img: np.ndarray, scene_index: int,
                 frame_index: int, prev_timestamp: int | None) -> dict[str, np.ndarray]:
    dt = 0.0 if prev_timestamp is None else (int(gt["timestamp"]) - int(prev_timestamp)) / 1e6
    return {
        "images": images,
        "ego2img": ego2img.astype(np.float32),
        "command": np.int64(gt["command"]),
        "ego_status": gt["ego_status"].astype(np.float32),
        "ego2world": gt["ego2world"].astype(np.float32),
        "dt": np.float32(dt),
        "scene_index": np.int64(scene_index),
        "frame_index": np.int64(frame_index),
        "is_first": np.bool_(frame_index == 0),
        "timestamp": np.int64(gt["timestamp"]),
    }


def _to_torch(sample: dict) -> dict:
    return {k: torch.from_numpy(np.asarray(v)) if not isinstance(v, torch.Tensor) else v
            for k, v in sample.items()}


def split_size(split: str, num_scenes: int | None) -> int:
    if split == "turning":
        return TURNING_SCENES if num_scenes is None else int(num_scenes)
    if num_scenes is None or num_scenes <= 0:
        raise ValueError("num_scenes must be a positive integer")
    return int(num_scenes)


class _SequenceDataset(Dataset):
    frames_per_scene = SCENE_SAMPLES
    num_scenes: int

    def __len__(self) -> int:
        return self.num_scenes * self.frames_per_scene

    def index(self, scene: int, frame: int) -> int:
        return scene * self.frames_per_scene + frame

    def locate(self, idx: int) -> tuple[int, int]:
        if not 0 <= idx < len(self):
            raise IndexError(idx)
        return divmod(int(idx), self.frames_per_scene)

    @property
    def scene_frames(self) -> list[list[int]]:
        """Dataset indices of every scene's frames, in order (for sequence lanes)."""
        return [[self.index(s, f) for f in range(self.frames_per_scene)] for s in range(self.num_scenes)]

    def targets(self, idx: int) -> dict:
        """Everything of one frame but the images (numpy)."""
        item = self.numpy_item(idx)
        item.pop("images", None)
        return item

    def all_targets(self) -> dict:
        """Every non-image array of the dataset stacked over frames (numpy)."""
        rows = [self.targets(i) for i in range(len(self))]
        return {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}


class WorldDataset(_SequenceDataset):
    """Renders frames on demand (no cache): simple, slower; tests and small experiments.

    Scenes are simulated lazily and the last ``keep_scenes`` are kept in memory.
    """

    def __init__(self, split: str, num_scenes: int | None, height: int, width: int,
                 keep_scenes: int = 4, scene_offset: int = 0, ego_reaction: float | None = None):
        self.split = split
        self.ego_reaction = ego_reaction_seconds(ego_reaction)
        self.num_scenes = split_size(split, num_scenes)
        self.height, self.width = int(height), int(width)
        self.scene_offset = int(scene_offset)
        self._cache: OrderedDict = OrderedDict()
        self.keep = keep_scenes

    @classmethod
    def for_config(cls, split: str, num_scenes: int | None, cfg: ModelConfig, **kw):
        return cls(split, num_scenes, cfg.image_height, cfg.image_width, **kw)

    def scene(self, i: int):
        """(Scene, SceneCamera) of scene ``i`` of this dataset."""
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        scene = load_split_scene(self.split, i + self.scene_offset, ego_reaction=self.ego_reaction)
        cam = SceneCamera(scene, self.height, self.width)
        self._cache[i] = (scene, cam)
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return scene, cam

    def numpy_item(self, idx: int) -> dict:
        s, f = self.locate(idx)
        scene, cam = self.scene(s)
        gt = frame_ground_truth(scene, f)
        gt["visible_px"] = visible_px(cam, f, gt["instance_ids"])
        prev = scene.timestamp(f - 1) if f > 0 else None
        out = frame_inputs(gt, cam.render(f), cam.ego2img, s, f, prev)
        out.update(frame_targets(gt))
        return out

    def __getitem__(self, idx: int) -> dict:
        return _to_torch(self.numpy_item(idx))


# ------------------------------------------------------------------------------------
# on-disk cache

def generate_split(split: str, num_scenes: int | None, out_dir, height: int, width: int,
                   seed_base: int | None = None, progress: bool = True,
                   ego_reaction: float | None = None) -> dict:
    """Render a split once into ``out_dir``: ``images.npy`` (a uint8 .npy memmap
    [S, 40, 6, H, W, 3]), ``targets.npz`` (every other array, leading dim S * 40) and
    ``meta.json``. ``seed_base`` offsets the scene indices (default 0: scenes 0..S-1 of the
    split's seed range); ``ego_reaction``: the ego driver's reaction time (default: the
    world's, :data:`~prismad.data.world.EGO_REACTION`), recorded in the metadata. Returns the
    metadata (sizes in bytes included)."""
    num = split_size(split, num_scenes)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = WorldDataset(split, num, height, width, keep_scenes=1, scene_offset=seed_base or 0,
                      ego_reaction=ego_reaction)
    f = SCENE_SAMPLES
    images = np.lib.format.open_memmap(out / "images.npy", mode="w+", dtype=np.uint8,
                                       shape=(num, f, 6, height, width, 3))
    arrays: dict[str, list] = {}
    turns = []
    it = range(num)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"data generate {split}", unit="scene")
    for s in it:
        scene, cam = ds.scene(s)
        turns.append(bool(scene.ego_turns))
        for fr in range(f):
            item = ds.numpy_item(ds.index(s, fr))
            images[s, fr] = item.pop("images")
            for k, v in item.items():
                arrays.setdefault(k, []).append(np.asarray(v))
    images.flush()
    del images
    np.savez(out / "targets.npz", **{k: np.stack(v) for k, v in arrays.items()})
    meta = {
        "version": CACHE_VERSION,
        "split": split,
        "num_scenes": num,
        "frames_per_scene": f,
        "height": height,
        "width": width,
        "scene_offset": int(seed_base or 0),
        "ego_reaction": ds.ego_reaction,
        "nmax": NMAX,
        "mmax": MMAX,
        "turning_scenes": int(sum(turns)),
        "images_bytes": int((out / "images.npy").stat().st_size),
        "targets_bytes": int((out / "targets.npz").stat().st_size),
    }
    meta["bytes_per_scene"] = int((meta["images_bytes"] + meta["targets_bytes"]) / max(num, 1))
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return meta


class CachedWorldDataset(_SequenceDataset):
    """Frames from a :func:`generate_split` cache; images are memory-mapped, not loaded."""

    def __init__(self, cache_dir):
        d = Path(cache_dir)
        meta_path = d / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(meta_path)
        self.meta = json.loads(meta_path.read_text())
        self.cache_dir = d  # derived caches (e.g. the perception cache of a frozen model) go here too
        if self.meta.get("version") != CACHE_VERSION:
            raise ValueError(f"{d}: cache version {self.meta.get('version')}, expected {CACHE_VERSION}")
        self.num_scenes = int(self.meta["num_scenes"])
        self.frames_per_scene = int(self.meta["frames_per_scene"])
        self.height, self.width = int(self.meta["height"]), int(self.meta["width"])
        self.images = np.load(d / "images.npy", mmap_mode="r")
        with np.load(d / "targets.npz") as z:
            self.arrays = {k: z[k] for k in z.files}
        if "gt_visible_px" not in self.arrays and "nuscenes_version" not in self.meta:
            # a synthetic cache rendered before boxes carried their visible pixels: count them
            # once (the renderer's id pass, no image is drawn again) into a file beside it
            self.arrays["gt_visible_px"] = _visibility_sidecar(self)

    def targets(self, idx: int) -> dict:
        self.locate(idx)
        return {k: v[idx] for k, v in self.arrays.items()}

    def all_targets(self) -> dict:
        return dict(self.arrays)

    def numpy_item(self, idx: int) -> dict:
        s, f = self.locate(idx)
        out = {k: v[idx] for k, v in self.arrays.items()}
        out["images"] = np.array(self.images[s, f])  # a writable copy of the memmap slice
        return out

    def __getitem__(self, idx: int) -> dict:
        return _to_torch(self.numpy_item(idx))


def visible_px(cam, sample: int, instance_ids: np.ndarray) -> np.ndarray:
    """The visible pixels (:meth:`SceneCamera.box_pixels`) of the boxes ``instance_ids`` at
    ``sample``, 0 for padding (-1)."""
    px = cam.box_pixels(sample)
    return np.array([px.get(int(i), 0) for i in instance_ids], np.int32)


def _visibility_sidecar(ds: "CachedWorldDataset") -> np.ndarray:
    """``gt_visible_px`` [frames, NMAX] of a synthetic cache without it, from
    ``visible_px.npy`` beside the cache, counted and written there on first use."""
    path = ds.cache_dir / "visible_px.npy"
    ids = ds.arrays["gt_instance_ids"]
    if path.is_file():
        vis = np.load(path)
        if vis.shape == ids.shape:
            return vis
    vis = np.zeros(ids.shape, np.int32)
    world = WorldDataset(ds.meta["split"], ds.num_scenes, ds.height, ds.width, keep_scenes=1,
                         scene_offset=int(ds.meta.get("scene_offset", 0)))
    from tqdm import tqdm

    for s in tqdm(range(ds.num_scenes), desc=f"data visibility {ds.meta['split']}", unit="scene"):
        _, cam = world.scene(s)
        for f in range(ds.frames_per_scene):
            i = ds.index(s, f)
            vis[i] = visible_px(cam, f, ids[i])
    replace_atomically(path, lambda f: np.save(f, vis))
    return vis


# ------------------------------------------------------------------------------------
# samplers

class SequenceSampler(Sampler):
    """Yields every scene's frames in order; the scene order is shuffled per epoch
    (seeded: ``seed + epoch``; call :meth:`set_epoch`)."""

    def __init__(self, dataset: _SequenceDataset, shuffle: bool = True, seed: int = 0):
        self.ds = dataset
        self.shuffle = shuffle
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def scene_order(self) -> np.ndarray:
        n = self.ds.num_scenes
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng(self.seed + self.epoch).permutation(n)

    def __iter__(self):
        for s in self.scene_order():
            for f in range(self.ds.frames_per_scene):
                yield self.ds.index(int(s), f)

    def __len__(self) -> int:
        return len(self.ds)


class SceneBatchSampler(SequenceSampler):
    """Batches of ``batch_size`` parallel lanes, each lane one scene advancing a frame per
    batch (row r of every batch is lane r). See the module docstring for state handling."""

    def __init__(self, dataset: _SequenceDataset, batch_size: int, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = False):
        super().__init__(dataset, shuffle, seed)
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.batch_size = int(batch_size)
        self.drop_last = drop_last

    def __iter__(self):
        order = list(self.scene_order())
        b = self.batch_size
        for g in range(0, len(order), b):
            group = order[g:g + b]
            if len(group) < b and self.drop_last:
                return
            for f in range(self.ds.frames_per_scene):
                yield [self.ds.index(int(s), f) for s in group]

    def __len__(self) -> int:
        groups = self.ds.num_scenes // self.batch_size if self.drop_last else math.ceil(
            self.ds.num_scenes / self.batch_size)
        return groups * self.ds.frames_per_scene


# Scenes per split of the default synthetic world (40 frames each at 2 Hz), and where
# `prismad train | eval` (and the benchmarks) keep its rendered splits.
DEFAULT_SCENES = {"train": 160, "val": 40, "test": 40, "turning": TURNING_SCENES}
CACHE_ROOT = Path("cache") / "synthetic"


def synthetic_cache_dir(root: Path, split: str, num: int, cfg: ModelConfig) -> Path:
    return root / f"{cfg.image_width}x{cfg.image_height}" / f"{split}-{num}"


def root_ego_reaction(d: Path) -> float | None:
    """The ego driver's reaction time of the caches beside ``d`` (its siblings under the same
    root and image size), so that a split rendered into a root is of the same world as the
    others there; None if there are none. Caches from before the option have 0."""
    values = set()
    for meta in d.parent.glob("*/meta.json"):
        if meta.parent != d:
            values.add(float(json.loads(meta.read_text()).get("ego_reaction", 0.0)))
    if len(values) > 1:
        raise ValueError(f"{d.parent}: its caches are of worlds with different ego reaction times "
                         f"{sorted(values)} s; keep one world per cache root")
    return values.pop() if values else None


def open_synthetic(split: str, cfg: ModelConfig, root: Path | None = None, num_scenes: int | None = None,
                   progress: bool = True) -> CachedWorldDataset:
    """A split of the synthetic world at the config's image size, rendered into its cache under
    ``root`` (default :data:`CACHE_ROOT`) on first use (by rank 0 under ``torchrun``; the others
    wait) and rendered again when the cache is of an older version. A split rendered into a
    root that holds caches already takes their world (:func:`root_ego_reaction`)."""
    if split not in DEFAULT_SCENES:
        raise ValueError(f"unknown split {split!r}: use one of {sorted(DEFAULT_SCENES)}")
    num = num_scenes or DEFAULT_SCENES[split]
    d = synthetic_cache_dir(root or CACHE_ROOT, split, num, cfg)
    import torch.distributed as dist

    def render():
        generate_split(split, num, d, cfg.image_height, cfg.image_width, progress=progress,
                       ego_reaction=root_ego_reaction(d))

    distributed = dist.is_available() and dist.is_initialized()
    if (not distributed or dist.get_rank() == 0) and not (d / "meta.json").is_file():
        render()
    if distributed:
        dist.barrier()  # the other ranks wait for rank 0's cache
    try:
        return CachedWorldDataset(d)
    except ValueError:  # an old cache version: rebuild it
        render()
        return CachedWorldDataset(d)
