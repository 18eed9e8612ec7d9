"""Three-stage training (paper §II-D) with resume and optional DistributedDataParallel.

Stage 1: perception + one base planner (SparseDrive protocol).
Stage 2: the base planner is replaced by the three experts (each starts as a copy of it), each
         trained on its own motion and planning losses, router off; perception keeps training.
Stage 3: perception and experts frozen (batch-norm statistics too); the router learns from the
         fused outputs with noisy top-K gating.

Every stage writes ``OUT/stageN/`` (``model.safetensors`` + ``config.json``, and
``train_state.pt`` with optimiser, RNG, lane states and position for an exact resume).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tqdm import tqdm

from prismad.checkpoint import load_model, save_checkpoint
from prismad.config import EXPERT_NAMES, ModelConfig
from prismad.model.prismad import PrismAD
from prismad.sequences import collate, lane_schedule, model_inputs
from prismad.train.perception_aux import (
    DenseAuxHead,
    box_denoising_loss,
    box_denoising_queries,
    dense_aux_loss,
    dense_aux_targets,
    line_denoising_loss,
    line_denoising_queries,
)
from prismad.train.losses import (
    bank_track_ids,
    box_weights,
    detection_loss,
    labels_in_range,
    map_loss,
    motion_loss,
    plan_collision_loss,
    plan_loss,
    status_loss,
    track_targets,
    weighted_total,
)

TRAIN_STATE = "train_state.pt"


@dataclass
class StageConfig:
    stage: int
    epochs: int = 4
    lanes: int = 8  # batch size: scenes advanced in parallel
    lr: float = 1e-4
    weight_decay: float = 1e-3
    warmup_steps: int = 50
    grad_clip: float = 10.0
    seed: int = 0
    train_top_k: int = 2  # stage 3: sparse top-K, as the paper trains it
    noisy_gating: bool = True  # stage 3: False gives the "gating" ablation
    checkpoint_every: int = 200  # steps
    max_steps: int | None = None  # stop early (tests, smoke runs)
    freeze_perception: bool = False  # stages 1-2: train the planner(s) alone (HeadTrainer)
    perception_aux: bool = True  # stages 1-2 with perception: query denoising + dense image supervision
    # a dense head that starts fresh on a trained perception (--init without its train state)
    # learns this many steps on detached features before its gradient reaches the backbone
    dense_warmup_steps: int = 300
    # > 0: every planner's plan also learns the ego-agent clearance hinge (plan_col,
    # losses.plan_collision_loss) at this weight; 0 (default): imitation only, as the paper trains
    collision_weight: float = 0.0
    # the box L1's weight of the BEV velocity (vx, vy) in detection and its denoising (1: SparseDrive's)
    velocity_weight: float = 1.0
    # the share of positive box-denoising copies that are lagged like a carried instance with a
    # wrong velocity (perception_aux.lagged_copies); 0: none, as the shipped perception trained
    dn_lag: float = 0.0
    # track-consistent matching (losses.track_targets): an instance carried from the last frame
    # stays matched to the GT instance it was matched to there; False: Hungarian alone, as the
    # shipped perception trained
    track_match: bool = False
    # with track_match: a carried instance further than this (m, BEV centre) from its object
    # counts as lost and is matched by Hungarian (None: no gate)
    track_gate: float | None = None
    # "observed": the detection head (and the matching that gives the motion targets) learns
    # only the boxes seen in the images (docs/ARCHITECTURE.md, "Observed boxes"); "all": every
    # box in range, seen or not (the shipped perception until 2026-12-21)
    detection_targets: str = "observed"


def detection_targets(batch: dict, range_xy: float, which: str = "observed"):
    """The GT labels the detection head learns: in range, and observed unless ``which`` is
    "all" (a batch without ``gt_visible_px``, as from nuScenes, whose converter keeps only
    observed boxes, counts as all observed)."""
    if which not in ("observed", "all"):
        raise ValueError(f"detection targets: 'observed' or 'all', got {which!r}")
    vis = batch.get("gt_visible_px") if which == "observed" else None
    return labels_in_range(batch["gt_boxes"], batch["gt_labels"], range_xy, vis)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device=None) -> bool:
    """Join a ``torchrun`` process group when launched by it: NCCL when training on CUDA (each
    process on the GPU ``LOCAL_RANK``), gloo on the CPU. ``device``: what the model trains on
    (default: the CPU)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_initialized()
    cuda = device is not None and torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(local_device(device))
    dist.init_process_group(backend="nccl" if cuda else "gloo")
    return True


def local_device(device=None) -> torch.device:
    """The device of this process: under ``torchrun`` on CUDA, ``cuda:LOCAL_RANK``."""
    dev = torch.device(device or "cpu")
    if dev.type == "cuda" and dev.index is None and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return dev


def stage_losses(model: PrismAD, out: dict, aux: dict, batch: dict, stage: int, dense_head=None,
                 inputs: dict | None = None, denoise: bool = False, generator=None,
                 dense_detached: bool = False, collision_weight: float = 0.0,
                 targets: str = "observed", velocity_weight: float = 1.0, dn_lag: float = 0.0,
                 track_ids: torch.Tensor | None = None, track_gate: float | None = None) -> dict:
    """Named loss terms of one batch for the given stage. With ``denoise`` (and the model's
    ``inputs``), the sparse heads also learn from noisy GT copies; with ``dense_head``, the
    image features from projected box centres (prismad/train/perception_aux.py), on detached
    features with ``dense_detached`` (the head learns, the backbone gets none of its gradient).
    ``targets``: the boxes detection learns (:func:`detection_targets`); ``velocity_weight``:
    the box L1's weight of vx, vy (:func:`losses.box_weights`); ``dn_lag``: the share of lagged
    box-denoising copies (:func:`~prismad.train.perception_aux.lagged_copies`); ``track_ids``
    [B, Nt] (stages 1-2): the GT instance id of each bank slot from the last frame, for
    track-consistent matching (:func:`losses.track_targets`, within ``track_gate`` metres when
    given); the ids of the new bank are left in ``aux["track_ids"]``."""
    terms = {}
    det_labels = detection_targets(batch, model.cfg.detection.range_xy, targets)
    weights = box_weights(velocity_weight)
    if stage in (1, 2):
        forced = None if track_ids is None else track_targets(track_ids, aux["det"]["slot"],
                                                              batch["gt_instance_ids"], det_labels)
        det_terms, assign = detection_loss(aux["det"]["layers"], batch["gt_boxes"], det_labels, weights,
                                           forced=forced, gate=track_gate)
        if track_ids is not None:
            aux["track_ids"] = bank_track_ids(assign, batch["gt_instance_ids"], aux["det"]["bank_keep"])
        terms.update(det_terms)
        terms.update(map_loss(aux["map"]["layers"], batch["gt_map_polylines"], batch["gt_map_labels"]))
        if denoise or dense_head is not None:
            terms.update(perception_aux_terms(model, aux, batch, inputs, det_labels, dense_head, denoise, generator,
                                              dense_detached, weights, dn_lag))
    else:
        with torch.no_grad():  # perception is frozen: only the assignment is needed
            _, assign = detection_loss(aux["det"]["layers"][-1:], batch["gt_boxes"], det_labels, weights)
    terms.update(planner_terms(aux["agent_index"], out["agent_boxes"][..., :2], assign, aux["experts"],
                               aux["fused"], batch, stage, collision_weight))
    return terms


def perception_aux_terms(model, aux, batch, inputs, det_labels, dense_head, denoise, generator,
                         dense_detached: bool = False, box_w=None, dn_lag: float = 0.0) -> dict:
    cfg = model.cfg
    feats, ego2img = aux["feats"], inputs["ego2img"]
    image_wh = (cfg.image_width, cfg.image_height)
    terms = {}
    if denoise:
        anchor, gidx, pos = box_denoising_queries(batch["gt_boxes"], det_labels, cfg.detection.range_xy, generator,
                                                  lag=dn_lag, dt=batch.get("dt"))
        layers = model.det_head.denoise(feats, ego2img, image_wh, anchor, gidx >= 0)
        terms.update(box_denoising_loss(layers, gidx, pos, batch["gt_boxes"], det_labels, box_w))
        anchor, gidx, pos = line_denoising_queries(batch["gt_map_polylines"], batch["gt_map_labels"], generator)
        layers = model.map_head.denoise(feats, ego2img, image_wh, anchor, gidx >= 0)
        terms.update(line_denoising_loss(layers, gidx, pos, batch["gt_map_polylines"], batch["gt_map_labels"]))
    if dense_head is not None:
        heat, depth = dense_head(feats[0].detach() if dense_detached else feats[0])
        targets = dense_aux_targets(batch["gt_boxes"], det_labels, ego2img, heat.shape[-2:], image_wh,
                                    cfg.num_det_classes)
        terms.update(dense_aux_loss(heat, depth, *targets))
    return terms


def planner_terms(agent_index, agent_centre, det_assign, per_expert, fused, batch: dict, stage: int,
                  collision_weight: float = 0.0) -> dict:
    """Motion, planning and ego-status terms: per planner in stages 1-2, on the fused outputs
    in stage 3. ``det_assign`` [B, N]: the GT box matched to each detection instance, or -1.
    ``collision_weight`` > 0 adds each plan's ego-agent clearance hinge (``plan_col``, already
    multiplied by it)."""
    terms = {}
    args = (agent_index, agent_centre, det_assign, batch["gt_agent_future"], batch["gt_agent_future_mask"],
            batch["gt_boxes"])
    plan_args = (batch["command"], batch["gt_ego_future"], batch["gt_ego_future_mask"])

    def collision(plan) -> dict:
        if collision_weight <= 0:
            return {}
        t = plan_collision_loss(plan, *plan_args, batch["gt_agent_future"], batch["gt_agent_future_mask"],
                                batch["gt_boxes"], batch["gt_labels"],
                                agent_future_yaw=batch.get("gt_agent_future_yaw"))
        return {k: collision_weight * v for k, v in t.items()}

    if stage in (1, 2):
        names = ["base"] if stage == 1 else list(EXPERT_NAMES)
        for name, e in zip(names, per_expert):
            parts = {**motion_loss(e["motion"], e["motion_score"], *args),
                     **plan_loss(e["plan"], e["plan_score"], *plan_args), **collision(e["plan"]),
                     **status_loss(e["ego_status"], batch["gt_ego_status"])}
            terms.update({f"{name}/{k}": v for k, v in parts.items()})
            # a diffusion planner's earlier cascade layers learn the same way (DiffusionDrive)
            for j, (plan, score) in enumerate(e.get("plan_cascade", ())):
                terms.update({f"{name}/cascade{j}/{k}": v for k, v in plan_loss(plan, score, *plan_args).items()})
    else:
        f = fused
        terms.update({f"fused/{k}": v for k, v in motion_loss(f["motion"], f["motion_prob"], *args, probs=True).items()})
        terms.update({f"fused/{k}": v for k, v in plan_loss(f["plan"], f["plan_prob"], *plan_args, probs=True).items()})
        terms.update({f"fused/{k}": v for k, v in collision(f["plan"]).items()})
    return terms


class Trainer:
    """``device``: where the model, its batches and the lane states live (default: the CPU;
    under ``torchrun`` on CUDA each process takes ``cuda:LOCAL_RANK``); ``precision``
    ``"bf16"``: the forward pass and the losses under ``torch.autocast`` (fp32 weights and
    optimiser)."""

    def __init__(self, model_cfg: ModelConfig, train_set, out_dir: str | Path, sc: StageConfig,
                 init_from: str | Path | None = None, val_fn=None, progress: bool = True,
                 device=None, precision: str = "fp32", train_config=None):
        from prismad.devices import autocast

        self.sc = sc
        self.train_config = train_config  # the run's TrainConfig (prismad.config), for meta.json
        self.data = train_set
        self.out = Path(out_dir) / f"stage{sc.stage}"
        self.rank, self.world = _dist_info()
        self.progress = progress and self.rank == 0
        self.val_fn = val_fn
        self.device = local_device(device)
        self.precision = precision
        autocast(self.device, precision)  # checks the name
        torch.manual_seed(sc.seed)
        self.model = self._build_model(model_cfg, init_from).to(self.device)
        self.model.set_stage(sc.stage)
        if sc.freeze_perception:
            for module in self.model.perception_modules():
                module.requires_grad_(False)
        if sc.stage == 3:
            self.model.router.use_noise = sc.noisy_gating and self.model.router.noise is not None
            if self.model.router.noise is not None and not self.model.router.use_noise:
                self.model.router.noise.requires_grad_(False)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        # training-only perception supervision: its head is saved with the optimiser state
        self.dense_head = None
        self.dense_warmup_until = 0  # steps of a fresh dense head on detached features
        # (on the device: the denoising queries are drawn there)
        gen_device = self.device if self.device.type != "meta" else "cpu"
        self.aux_gen = torch.Generator(device=gen_device).manual_seed(sc.seed + 1)
        if sc.stage in (1, 2) and sc.perception_aux and not sc.freeze_perception:
            self.dense_head = DenseAuxHead(model_cfg).to(self.device)
            if init_from is not None:  # continuing a perception: its dense head continues too
                if not _load_dense_head(self.dense_head, init_from):
                    # none saved (a shipped checkpoint): the fresh head warms up first
                    self.dense_warmup_until = sc.dense_warmup_steps
            self.params += list(self.dense_head.parameters())
        self.optimizer = torch.optim.AdamW(self.params, lr=sc.lr, weight_decay=sc.weight_decay)
        self.ddp = None
        if self.world > 1:
            # a batch without GT boxes leaves some branches without gradient
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids,
                                                                 find_unused_parameters=True)
        self.step = 0
        self.epoch = 0
        self.pos = 0  # step within the epoch
        self.lane_state = self.model.initial_state(sc.lanes)
        # track-consistent matching: the GT instance id of each lane's bank instance (-1: none)
        self.track_ids = torch.full((sc.lanes, model_cfg.detection.num_temporal), -1, dtype=torch.long,
                                    device=self.device)
        self.history: list[dict] = []

    def _build_model(self, cfg: ModelConfig, init_from) -> PrismAD:
        stage = self.sc.stage
        if stage == 1:
            model = PrismAD(cfg, with_base_planner=True)
            if init_from:  # e.g. anchors computed beforehand
                model.load_state_dict(_load_partial(init_from, model), strict=False)
            return model
        if init_from is None:
            raise ValueError(f"stage {stage} starts from the previous stage's checkpoint (--init)")
        if stage == 2:
            from prismad.checkpoint import load_state_dict, read_config

            model = PrismAD(read_config(init_from), with_base_planner=True)
            sd = load_state_dict(init_from)
            model.load_state_dict(sd, strict=False)
            if not any(k.startswith("base_planner.") for k in sd):
                raise ValueError(f"{init_from}: not a stage-1 checkpoint (no base planner)")
            model.init_experts_from_base()
            return model
        # stage 3 trains the router of a stage-2 checkpoint (or continues a stage-3 one)
        return load_model(init_from, stages=(2, 3))

    # -- resume ------------------------------------------------------------------------------
    def save(self) -> None:
        if self.rank != 0:
            return
        meta = {"stage": self.sc.stage, "step": self.step, "epoch": self.epoch,
                "stage_config": asdict(self.sc), "history": self.history[-50:]}
        if self.train_config is not None:
            meta["train_config"] = self.train_config.to_dict()
        save_checkpoint(self.model, self.out, meta=meta)
        state = {
            "optimizer": self.optimizer.state_dict(),
            "step": self.step, "epoch": self.epoch, "pos": self.pos,
            "rng": torch.get_rng_state(),
            "lane_state": self.lane_state,
            "track_ids": self.track_ids,
            "aux_gen": self.aux_gen.get_state(),
        }
        if self.dense_head is not None:
            state["dense_head"] = self.dense_head.state_dict()
        tmp = self.out / (TRAIN_STATE + ".tmp")
        torch.save(state, tmp)
        tmp.replace(self.out / TRAIN_STATE)

    def try_resume(self) -> bool:
        path = self.out / TRAIN_STATE
        if not path.is_file():
            return False
        from prismad.checkpoint import load_state_dict

        self.model.load_state_dict(load_state_dict(self.out), strict=True)
        state = torch.load(path, map_location="cpu", weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])  # (moves its tensors to the params')
        self.step, self.epoch, self.pos = state["step"], state["epoch"], state["pos"]
        torch.set_rng_state(state["rng"])
        self.lane_state = {k: v.to(self.device) for k, v in state["lane_state"].items()}
        if "track_ids" in state and state["track_ids"].shape == self.track_ids.shape:
            self.track_ids = state["track_ids"].to(self.device)
        if "aux_gen" in state:
            try:
                self.aux_gen.set_state(state["aux_gen"])
            except RuntimeError:  # saved on another device kind: the stream restarts from the seed
                pass
        if self.dense_head is not None and "dense_head" in state:
            self.dense_head.load_state_dict(state["dense_head"])
        return True

    # -- loop ---------------------------------------------------------------------------------
    def _lr(self) -> float:
        sc = self.sc
        total = max(self.total_steps, 1)
        if self.step < sc.warmup_steps:
            return sc.lr * (self.step + 1) / sc.warmup_steps
        return sc.lr * 0.5 * (1 + math.cos(math.pi * min(self.step / total, 1.0)))

    def epoch_schedule(self, epoch: int) -> list:
        """The steps of one epoch (each a list of lane slots), a pure function of the epoch."""
        return lane_schedule(self.data.scene_frames, self.sc.lanes, self.sc.seed, epoch, self.rank, self.world)

    def _steps_per_epoch(self) -> int:
        return len(self.epoch_schedule(0))

    def train_step(self, slots) -> dict:
        from prismad.devices import autocast, to_device

        dev = self.device
        lanes = torch.tensor([s.lane for s in slots], device=dev)
        batch = to_device(collate([self.data[s.index] for s in slots]), dev)
        state = {k: v[lanes] for k, v in self.lane_state.items()}
        state["valid"] = state["valid"] & ~torch.tensor([s.first for s in slots], device=dev)
        inputs = model_inputs(batch, self.sc.train_top_k if self.sc.stage == 3 else 3)
        self.model.train()
        fwd = self.ddp if self.ddp is not None else self.model
        aux_on = self.sc.perception_aux and not self.sc.freeze_perception
        if self.dense_head is not None:
            self.dense_head.train()
        track = self.sc.track_match and not self.sc.freeze_perception and self.sc.stage in (1, 2)
        with autocast(dev, self.precision):
            out, new_state, aux = fwd(inputs, state)
            terms = stage_losses(self.model, out, aux, batch, self.sc.stage, self.dense_head, inputs,
                                 denoise=aux_on and self.sc.stage in (1, 2), generator=self.aux_gen,
                                 dense_detached=self.step < self.dense_warmup_until,
                                 collision_weight=self.sc.collision_weight,
                                 targets=self.sc.detection_targets, velocity_weight=self.sc.velocity_weight,
                                 dn_lag=self.sc.dn_lag, track_ids=self.track_ids[lanes] if track else None,
                                 track_gate=self.sc.track_gate)
        if track:
            self.track_ids[lanes] = aux["track_ids"]
        logs = self.optimise({k: v.float() if isinstance(v, torch.Tensor) else v for k, v in terms.items()})
        for k, v in new_state.items():  # no gradient through time (SparseDrive detaches too)
            self.lane_state[k][lanes] = v.detach().to(self.lane_state[k].dtype)
        return logs

    def optimise(self, terms: dict) -> dict:
        """One AdamW step on the weighted loss terms (scheduled LR, clipped gradients); the logs."""
        loss = weighted_total(terms)
        for g in self.optimizer.param_groups:
            g["lr"] = self._lr()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, self.sc.grad_clip)
        self.optimizer.step()
        return {"loss": float(loss.detach()), "grad_norm": float(grad_norm),
                **{k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in terms.items()}}

    def fit(self) -> dict:
        sc = self.sc
        per_epoch = self._steps_per_epoch()
        # the LR schedule spans the planned epochs; max_steps only stops early, so a run cut
        # short and resumed follows the same schedule as an uninterrupted one
        self.total_steps = per_epoch * sc.epochs
        stop = self.total_steps if sc.max_steps is None else min(self.total_steps, sc.max_steps)
        bar = tqdm(total=stop, initial=self.step, desc=f"stage {sc.stage}",
                   disable=not self.progress, dynamic_ncols=True)
        t0 = time.time()
        running: dict = {}
        while self.epoch < sc.epochs and self.step < stop:
            schedule = self.epoch_schedule(self.epoch)
            while self.pos < len(schedule) and self.step < stop:
                logs = self.train_step(schedule[self.pos])
                self.pos += 1
                self.step += 1
                for k, v in logs.items():
                    running[k] = 0.9 * running.get(k, v) + 0.1 * v
                bar.update(1)
                bar.set_postfix(loss=f"{running['loss']:.3f}", lr=f"{self._lr():.1e}")
                if self.step % 25 == 0:
                    self.history.append({"step": self.step, **{k: round(v, 5) for k, v in running.items()}})
                if self.step % sc.checkpoint_every == 0:
                    self.save()
            if self.pos >= len(schedule):
                self.epoch += 1
                self.pos = 0
                if self.val_fn is not None and self.rank == 0:
                    val = self.val_fn(self.model)
                    self.history.append({"step": self.step, "epoch": self.epoch, "val": val})
                    tqdm.write(f"stage {sc.stage} epoch {self.epoch}: val {json.dumps(val)}")
                self.save()
        bar.close()
        self.save()
        return {"stage": sc.stage, "steps": self.step, "seconds": round(time.time() - t0, 1),
                "final": {k: round(v, 5) for k, v in running.items()}}


def _load_dense_head(head, init_from) -> bool:
    """Load the training-only dense head saved beside ``init_from`` (its train_state.pt), when
    it is there and fits; True when it was loaded. A random head's gradient would otherwise
    disturb the trained backbone it continues (measured: a restart without it lost all of the
    last epochs' gain in the first 600 steps), so without one the trainer warms the fresh head
    up on detached features first (``StageConfig.dense_warmup_steps``)."""
    path = Path(init_from)
    state_file = (path if path.is_dir() else path.parent) / TRAIN_STATE
    if not state_file.is_file():
        return False
    sd = torch.load(state_file, map_location="cpu", weights_only=False).get("dense_head")
    own = head.state_dict()
    if sd and all(k in sd and sd[k].shape == v.shape for k, v in own.items()):
        head.load_state_dict(sd)
        return True
    return False


def _load_partial(path, model) -> dict:
    from prismad.checkpoint import load_state_dict

    sd = load_state_dict(path)
    own = model.state_dict()
    return {k: v for k, v in sd.items() if k in own and own[k].shape == v.shape}
