"""PrismAD: sparse perception -> semantic partition -> three planning experts -> router -> fusion.

``PrismAD.forward(inputs, state)`` is a pure function of the docs/ARCHITECTURE.md §4 inputs and temporal
state; it returns the docs/ARCHITECTURE.md §4 outputs, the new state and auxiliary tensors for training.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import nn

from prismad.config import EXPERT_NAMES, ModelConfig
from prismad.model.backbone import build_image_encoder
from prismad.model.collision_check import collision_checked_plan
from prismad.model.experts import PlanningExpert
from prismad.model.fusion import FUSED_KEYS, empty_fused, expert_contribution, select_command
from prismad.model.layers import gather_rows, inverse_4x4
from prismad.model.partition import EgoEncoder, SemanticPartition, ego_motion_from
from prismad.model.perception import SparseHead, aggregation_table
from prismad.model.router import INTERACTION, Router, check_routing_inputs, gate, top_k_active

STAGES = (1, 2, 3)
# how forward runs: eagerly (None), or traced by the ONNX exporter (export/onnx_export.py)
TRACES = (None, "dynamo", "legacy")


@dataclass
class PlanStep:
    """What the planning step (:meth:`PrismAD.plan_step`, steps 2-5 of ``forward``) returns.

    ``expert_rows``: the rows each expert processed (sparse execution's evidence): Python ints,
    or int64 graph scalars while traced (counted from each expert's own output inside the
    graph, so the exported file reports what its sub-graphs processed)."""

    agents: dict  # the top-A agents: index, anchor, labels, scores, boxes, sincos
    fused: dict  # FUSED_KEYS, weighted over each row's active experts
    per_expert: list  # each expert's outputs (None: skipped; stage 1: the base planner's alone)
    route_motion: torch.Tensor  # [B, 3] gate weights of the motion head
    route_plan: torch.Tensor  # [B, 3] of the planning head
    executed: torch.Tensor  # [B, 3] bool: the expert ran on the row
    router_logits: torch.Tensor | None  # [B, 6] (stage 3; None before)
    active_motion: torch.Tensor  # [B, 3] bool: top-K of the motion head
    active_plan: torch.Tensor  # [B, 3] bool: of the planning head
    expert_rows: list


class PrismAD(nn.Module):
    def __init__(self, cfg: ModelConfig, with_base_planner: bool = False):
        super().__init__()
        self.cfg = cfg.validate()
        self.encoder = build_image_encoder(cfg)  # .backbone (ResNet) and .neck (FPN)
        self.det_head = SparseHead(cfg, "box")
        self.map_head = SparseHead(cfg, "polyline")
        self.ego_encoder = EgoEncoder(cfg)
        self.partition = SemanticPartition(cfg)
        self.experts = nn.ModuleList(PlanningExpert(cfg) for _ in EXPERT_NAMES)
        self.router = Router(cfg)
        # Stage 1's single planner reads every token group; stage 2 copies it into the experts.
        self.base_planner = PlanningExpert(cfg) if with_base_planner else None
        # Shared k-means anchors (the training step computes them from data and stores them).
        self.register_buffer("motion_anchors", default_motion_anchors(cfg))
        self.register_buffer("plan_anchors", default_plan_anchors(cfg))
        if cfg.planner.kind == "diffusion":
            # the one noise sample every diffusion planner starts inference from (seeded; the
            # same for every expert, row and frame: deterministic plans, mode i alike everywhere)
            self.register_buffer("plan_noise", default_plan_noise(cfg))
        self.stage = 3
        self.fusion = "router"  # or "uniform": equal weights over the top-K (ablation)

    # -- training hooks ------------------------------------------------------------------
    def perception_modules(self) -> list[nn.Module]:
        """What perception computes from the cameras and the ego's own motion (frozen and
        cached with ``--freeze-perception``). The partition's intent encoder (command and ego
        status) is planner-side: it trains with the base planner in stage 1."""
        return [self.encoder, self.det_head, self.map_head, self.ego_encoder]

    def set_stage(self, stage: int) -> None:
        """1: perception + base planner; 2: perception + experts on their own losses, router off;
        3: perception and experts frozen (batch-norm statistics too), router trained.

        Modules a stage does not use are frozen too, so distributed training sees no unused
        parameters."""
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}")
        if stage == 1 and self.base_planner is None:
            raise ValueError("stage 1 needs a model built with with_base_planner=True")
        self.stage = stage
        trained = {
            1: self.perception_modules() + [self.partition, self.base_planner],
            2: self.perception_modules() + list(self.experts),
            3: [self.router],
        }[stage]
        for param in self.parameters():
            param.requires_grad_(False)
        for module in trained:
            for param in module.parameters():
                param.requires_grad_(True)
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.stage == 3:
            for module in self.perception_modules() + list(self.experts):
                module.eval()
        return self

    @torch.no_grad()
    def init_experts_from_base(self) -> None:
        """Stage 2 starts every expert from the stage-1 planner, then drops it."""
        if self.base_planner is None:
            raise ValueError("no base planner to copy")
        for expert in self.experts:
            expert.load_state_dict(self.base_planner.state_dict())
        self.base_planner = None

    # -- forward -------------------------------------------------------------------------
    def forward(self, inputs: dict, state: dict, execution: str = "sparse",
                trace: str | None = None) -> tuple[dict, dict, dict]:
        """One frame for every row: (outputs, new state, aux). ``execution``: ``sparse`` (each
        expert on the rows that select it) or ``dense`` (every expert on every row). ``trace``:
        None when run eagerly; ``"dynamo"`` or ``"legacy"`` while the ONNX exporter traces it
        (no Python-side value checks or skips; ``"dynamo"``: the gated experts each inside
        ``torch.cond``, an ONNX ``If``, which the legacy TorchScript exporter cannot trace)."""
        if execution not in ("sparse", "dense"):
            raise ValueError("execution must be 'sparse' or 'dense'")
        if trace not in TRACES:
            raise ValueError(f"trace must be one of {TRACES}")
        cfg = self.cfg
        top_k, expert_mask = inputs["top_k"], inputs["expert_mask"]
        if trace is None:
            check_routing_inputs(top_k, expert_mask)
        valid = state["valid"]
        st = sanitize_state(state, valid)
        ego2world = inputs["ego2world"]
        if trace is not None:  # ONNX has no solve: the same product by an elementwise 4x4 inverse
            prev2cur = inverse_4x4(ego2world) @ st["ego2world"]
        else:
            prev2cur = torch.linalg.solve(ego2world, st["ego2world"])  # inv(cur) @ prev
        prev2cur = torch.where(valid[:, None, None], prev2cur, torch.eye(4, device=valid.device).expand_as(prev2cur))
        dt = torch.where(valid, inputs["dt"], torch.zeros_like(inputs["dt"]))
        ego_status = inputs["ego_status"]
        command = inputs["command"]

        # 1. Perception: image features, sparse detection and map instances, ego token.
        feats = self.encoder(inputs["images"])
        image_wh = (cfg.image_width, cfg.image_height)
        ego2img = inputs["ego2img"]
        # the channels-last feature table of the fast deformable aggregation, once for both heads
        table = aggregation_table(feats) if self.det_head.needs_table or self.map_head.needs_table else None
        det = self.det_head(feats, ego2img, image_wh,
                            {"feat": st["det_feat"], "anchor": st["det_anchor"], "conf": st["det_conf"]},
                            prev2cur, dt, valid, table=table)
        map_ = self.map_head(feats, ego2img, image_wh,
                             {"feat": st["map_feat"], "anchor": st["map_anchor"], "conf": st["map_conf"]},
                             prev2cur, dt, valid, table=table)
        motion = ego_motion_from(prev2cur, dt, valid)  # [B, 4]: the last frame interval
        ego_token = self.ego_encoder(feats, motion)
        # the ego's motion over its last intervals (cfg.ego_motion_rows), oldest first, this one last
        ego_motion = torch.cat([st["ego_motion"][:, 1:], motion[:, None]], 1)

        # 2.-5. Partition, shared queries, router, experts (also run alone on cached perception).
        step = self.plan_step(det, map_, ego_token, {**st, "ego_motion": ego_motion}, command, ego_status,
                              top_k, expert_mask, execution, trace)
        agents, fused = step.agents, step.fused

        # 6. Decode the fused outputs to the interface.
        plan, plan_modes, plan_prob = select_command(fused["plan"], fused["plan_prob"], command)
        if cfg.planner.collision_check and not self.training:
            plan = collision_checked_plan(plan, agents["boxes"], agents["scores"], fused["motion"],
                                          fused["motion_prob"], cfg.planner.collision_check_score)
        map_out = self._select_map(map_)
        outputs = {
            "plan": plan,
            "plan_modes": plan_modes,
            "plan_mode_scores": plan_prob,
            "agent_boxes": agents["boxes"],
            "agent_labels": agents["labels"],
            "agent_scores": agents["scores"],
            "agent_motion": fused["motion"],
            "agent_motion_scores": fused["motion_prob"],
            **map_out,
            "route_motion": step.route_motion,
            "route_plan": step.route_plan,
            "expert_active": step.executed,
        }
        new_state = self._new_state(det, map_, ego_token, st, ego2world, ego_motion)
        aux = {
            "det": det,
            "map": map_,
            "agent_index": agents["index"],
            "experts": step.per_expert,
            "fused": fused,
            "router_logits": step.router_logits,
            "active_motion": step.active_motion,
            "active_plan": step.active_plan,
            "expert_rows": step.expert_rows,  # rows each expert processed (PlanStep)
            "ego_token": ego_token,
            "ego_motion": ego_motion,
            "feats": feats,  # for training-only supervision (prismad/train/perception_aux.py)
        }
        return outputs, new_state, aux

    def plan_step(self, det: dict, map_: dict, ego_token, st: dict, command, ego_status, top_k, expert_mask,
                  execution: str = "sparse", trace: str | None = None) -> PlanStep:
        """Steps 2-5 of ``forward`` on perception outputs: partition, the shared queries, the
        router (per stage) and the experts. Training with frozen perception runs this alone on
        cached perception outputs (``prismad/train/headtrain.py``)."""
        # 2. Semantic partition: X_e = [T_e; x_ego] for e in {interaction, geometry, intent};
        # the ego query is perception's ego token with, when configured, its motion history.
        ego_token = self.partition.ego_query(ego_token, st["ego_motion"])
        groups = self.partition(det, map_, ego_token, command, ego_status)

        # 3. Shared queries: the top-A agents and the ego, with their perception-level history.
        agents = self._select_agents(det)
        expert_inputs = self._expert_inputs(agents, det, ego_token, st)

        # 4. Router -> per-head top-K -> weights (stage 2: router off, all experts equal).
        if self.stage >= 3:
            logits, _ = self.router(ego_token, groups["det_tokens"], groups["map_tokens"], command, ego_status)
            if self.fusion == "uniform":  # all logits equal: fixed tie-break order, equal weights
                logits = torch.zeros_like(logits)
            active_m = top_k_active(logits[:, :3], top_k, expert_mask)
            active_p = top_k_active(logits[:, 3:], top_k, expert_mask)
            w_motion, w_plan = gate(logits[:, :3], active_m), gate(logits[:, 3:], active_p)
        elif self.stage == 2:  # router off: every expert on every row, equal weights
            logits = None
            active_m = active_p = torch.ones_like(expert_mask)
            w_motion = w_plan = torch.full(expert_mask.shape, 1.0 / 3, device=expert_mask.device)
        else:  # stage 1: the single base planner stands in the interaction expert's place
            logits = None
            active_m = active_p = torch.zeros_like(expert_mask) | torch.tensor([True, False, False],
                                                                               device=expert_mask.device)
            w_motion = w_plan = active_m.float()
        executed = active_m | active_p

        # 5. Experts: each runs only on the rows that activate it (sparse) or on all (dense).
        if self.stage == 1:
            fused, per_expert, rows = self._run_base_planner(expert_inputs, groups)
        else:
            fused, per_expert, rows = self._run_experts(expert_inputs, groups, executed, w_motion, w_plan,
                                                        execution, trace)

        return PlanStep(agents=agents, fused=fused, per_expert=per_expert, route_motion=w_motion,
                        route_plan=w_plan, executed=executed, router_logits=logits,
                        active_motion=active_m, active_plan=active_p, expert_rows=rows)

    def _run_experts(self, expert_inputs, groups, executed, w_motion, w_plan, execution, trace):
        if trace == "dynamo" and execution == "sparse" and self.stage != 2:
            return self._run_experts_cond(expert_inputs, groups, executed, w_motion, w_plan)
        b = executed.shape[0]
        fused = None
        per_expert = []
        rows_run = []  # ints; graph scalars while traced
        for e, expert in enumerate(self.experts):
            tokens, token_pos = groups[EXPERT_NAMES[e]]
            x = dict(expert_inputs, tokens=tokens, token_pos=token_pos)
            if execution == "dense" or self.stage == 2 or e == INTERACTION:
                # the interaction expert is active on every row (top_k_active): its sparse
                # rows are all rows, so it runs without the gather and the scatter
                rows = None
                out = expert(x)
                contrib = expert_contribution(out, w_motion[:, e], w_plan[:, e])
                if trace is None:
                    rows_run.append(b)
            else:
                rows = executed[:, e].nonzero().squeeze(1)
                if trace is None:
                    rows_run.append(int(rows.numel()))
                    if rows.numel() == 0:
                        per_expert.append(None)
                        continue
                out = expert({k: (v.index_select(0, rows) if k != "plan_anchor" else v) for k, v in x.items()})
                contrib = expert_contribution(out, w_motion[rows, e], w_plan[rows, e])
            if trace is not None:
                rows_run.append(_rows_of(out))
            per_expert.append(out)
            if fused is None and rows is None:  # the first expert on all rows: 0 + x is x
                fused = contrib
                continue
            if fused is None:
                fused = empty_fused(b, out)
            for k in FUSED_KEYS:
                fused[k] = fused[k] + contrib[k] if rows is None else fused[k].index_add(0, rows, contrib[k])
        return fused, per_expert, rows_run

    def _run_experts_cond(self, expert_inputs, groups, executed, w_motion, w_plan):
        """The sparse path for the ONNX export. The interaction expert is active on every row
        (``top_k_active``), so it runs on all rows in the main graph, and its weighted outputs
        start the fused ones (no zeros, gather or scatter). Geometry and intent each sit inside
        ``torch.cond(any row activates it)`` -> an ONNX ``If``. Then: the sparse path's gather
        -> expert -> index_add into the fused outputs; else: the fused outputs unchanged. A
        skipped expert is one node instead of its whole sub-graph dispatched on 0-row tensors.
        The experts add in the same order as in :meth:`_run_experts`, so the sums are the same."""
        n = len(FUSED_KEYS)
        any_row = executed.any(0)  # [3]: does some row activate the expert
        rows_run = []
        fused = None
        for e, expert in enumerate(self.experts):
            tokens, token_pos = groups[EXPERT_NAMES[e]]
            x = dict(expert_inputs, tokens=tokens, token_pos=token_pos)
            if e == INTERACTION:
                out = expert(x)
                contrib = expert_contribution(out, w_motion[:, e], w_plan[:, e])
                fused = tuple(contrib[k] for k in FUSED_KEYS)
                rows_run.append(_rows_of(out))
                continue
            keys = tuple(x)

            # the expert's column of the routing tensors is taken inside the branch: a skipped
            # expert runs none of its ops
            def run(active, wm, wp, *flat, e=e, expert=expert, keys=keys):
                fused_in, xs = flat[:n], dict(zip(keys, flat[n:]))
                rows = active[:, e].nonzero().squeeze(1)
                out = expert({k: (v.index_select(0, rows) if k != "plan_anchor" else v) for k, v in xs.items()})
                contrib = expert_contribution(out, wm[rows, e], wp[rows, e])
                return tuple(f.index_add(0, rows, contrib[k]) for f, k in zip(fused_in, FUSED_KEYS)) + (_rows_of(out),)

            def skip(active, wm, wp, *flat):
                # cond branches may not return their inputs: copies (ONNX: Identity)
                return tuple(f.clone() for f in flat[:n]) + (torch.zeros((), dtype=torch.long, device=active.device),)

            *fused, rows = torch.cond(any_row[e], run, skip,
                                      (executed, w_motion, w_plan, *fused, *(x[k] for k in keys)))
            rows_run.append(rows)
        return dict(zip(FUSED_KEYS, fused)), [None] * len(self.experts), rows_run

    def _run_base_planner(self, expert_inputs, groups):
        """Stage 1: one planner over every group (the ego token once, at the end)."""
        inter, geo, intent = (groups[n] for n in EXPERT_NAMES)
        tokens = torch.cat([geo[0][:, :-1], intent[0][:, :-1], inter[0]], 1)
        token_pos = torch.cat([geo[1][:, :-1], intent[1][:, :-1], inter[1]], 1)
        out = self.base_planner(dict(expert_inputs, tokens=tokens, token_pos=token_pos))
        ones = torch.ones(out["plan"].shape[0], device=out["plan"].device)
        return expert_contribution(out, ones, ones), [out], [0, 0, 0]

    # -- pieces of forward -----------------------------------------------------------------
    def _select_agents(self, det: dict) -> dict:
        a = self.cfg.planner.num_agents
        score, index = det["conf"].topk(a, dim=1)
        anchor = gather_rows(det["anchor"], index)
        labels = gather_rows(det["logits"], index).argmax(-1)
        sincos = anchor[..., 6:8]
        sincos = sincos / sincos.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        boxes = torch.cat([anchor[..., 0:3], anchor[..., 3:6].exp(), sincos, anchor[..., 8:10]], -1)
        return {"index": index, "anchor": anchor, "labels": labels, "scores": score,
                "boxes": boxes, "sincos": sincos}

    def _expert_inputs(self, agents: dict, det: dict, ego_token, st: dict) -> dict:
        index = agents["index"]
        slot = torch.gather(det["slot"], 1, index)  # [B, A], -1 for new instances
        hist, hist_mask = _history(st["agent_hist"], st["agent_hist_mask"], slot)
        return {
            "agent_feat": gather_rows(det["feature"], index),
            "agent_pos": gather_rows(det["embed"], index),
            "agent_hist": hist,
            "agent_hist_mask": hist_mask,
            "ego_feat": ego_token,
            "ego_hist": st["ego_hist"][:, :, None],
            "ego_hist_mask": st["ego_hist_mask"][:, :, None],
            "motion_anchor": self.motion_anchors[agents["labels"]],
            "agent_yaw": agents["sincos"],
            "agent_center": agents["anchor"][..., 0:2],
            "plan_anchor": self.plan_anchors,
            **self._plan_noise(ego_token.shape[0]),
        }

    def _plan_noise(self, batch: int) -> dict:
        """Diffusion planners: the noise sample (and, training, the timesteps) of each row,
        drawn here once for all experts, so every expert denoises the same noisy anchors.
        Training (stages 1-2): fresh truncated noise per row from torch's RNG; otherwise the
        model's fixed sample (``plan_noise``)."""
        if self.cfg.planner.kind != "diffusion":
            return {}
        planners = [self.base_planner] if self.stage == 1 else list(self.experts)
        if self.stage in (1, 2) and planners[0] is not None and planners[0].training:
            schedule = planners[0].plan_decoder.schedule
            dev = self.plan_anchors.device
            return {"plan_noise": torch.randn((batch, *self.plan_anchors.shape), device=dev),
                    "plan_t": schedule.sample_timesteps(batch, device=dev)}
        return {"plan_noise": self.plan_noise.expand(batch, *self.plan_noise.shape)}

    def _select_map(self, map_: dict) -> dict:
        m = self.cfg.num_map_out
        score, index = map_["conf"].topk(m, dim=1)
        poly = gather_rows(map_["anchor"], index).view(index.shape[0], m, -1, 2)
        labels = gather_rows(map_["logits"], index).argmax(-1)
        return {"map_polylines": poly, "map_labels": labels, "map_scores": score}

    def _new_state(self, det, map_, ego_token, st, ego2world, ego_motion) -> dict:
        keep = det["bank_keep"]
        slot = torch.gather(det["slot"], 1, keep)
        hist, hist_mask = _history(st["agent_hist"], st["agent_hist_mask"], slot)
        current = gather_rows(det["feature"], keep)[:, None]
        ego_hist = st["ego_hist"]
        b = keep.shape[0]
        return {
            "valid": torch.ones(b, dtype=torch.bool, device=keep.device),
            "det_feat": det["bank"]["feat"],
            "det_anchor": det["bank"]["anchor"],
            "det_conf": det["bank"]["conf"],
            "map_feat": map_["bank"]["feat"],
            "map_anchor": map_["bank"]["anchor"],
            "map_conf": map_["bank"]["conf"],
            "agent_hist": torch.cat([hist[:, 1:], current], 1),
            "agent_hist_mask": torch.cat([hist_mask[:, 1:], torch.ones_like(hist_mask[:, :1])], 1),
            "ego_hist": torch.cat([ego_hist[:, 1:], ego_token], 1),
            "ego_hist_mask": torch.cat([st["ego_hist_mask"][:, 1:], torch.ones_like(st["ego_hist_mask"][:, :1])], 1),
            "ego_motion": ego_motion,
            "ego2world": ego2world,
        }

    # -- conveniences ------------------------------------------------------------------------
    def initial_state(self, batch: int) -> dict:
        from prismad.interface import empty_state

        dev = self.plan_anchors.device
        return {k: torch.from_numpy(v).to(dev) for k, v in empty_state(self.cfg, batch).items()}


def _rows_of(out: dict) -> torch.Tensor:
    """Rows an expert produced (= rows it received), as an int64 graph scalar."""
    return torch.ones_like(out["plan_score"][:, 0, 0], dtype=torch.long).sum()


@dataclass
class Perception:
    """What the planning step reads of perception (batch first): the detection and map
    instances, the ego token, and the agents' and the ego's queued history from the state.
    Head training caches it per frame (``prismad/train/headtrain.py``), the planning-head
    benchmark exports its fields as a graph's inputs (``benchmarks/head.py``)."""
    det_feature: torch.Tensor
    det_embed: torch.Tensor
    det_conf: torch.Tensor
    det_anchor: torch.Tensor
    det_logits: torch.Tensor
    det_slot: torch.Tensor
    map_feature: torch.Tensor
    map_embed: torch.Tensor
    map_conf: torch.Tensor
    ego_token: torch.Tensor
    agent_hist: torch.Tensor
    agent_hist_mask: torch.Tensor
    ego_hist: torch.Tensor
    ego_hist_mask: torch.Tensor
    ego_motion: torch.Tensor  # [B, H, 4]: the ego's motion over its last H intervals, this one last

    @classmethod
    def of(cls, aux: dict, state: dict) -> "Perception":
        """From a forward pass's ``aux`` and the sanitised state it read."""
        det, map_ = aux["det"], aux["map"]
        return cls(det["feature"], det["embed"], det["conf"], det["anchor"], det["logits"],
                   det["slot"], map_["feature"], map_["embed"], map_["conf"], aux["ego_token"],
                   state["agent_hist"], state["agent_hist_mask"], state["ego_hist"],
                   state["ego_hist_mask"], aux["ego_motion"])

    def tensors(self) -> dict[str, torch.Tensor]:
        """Field name -> tensor (the same tensors, not copies)."""
        return {name: getattr(self, name) for name in PERCEPTION_KEYS}


PERCEPTION_KEYS = tuple(f.name for f in fields(Perception))


def plan_step_from(model: PrismAD, perception: "Perception | dict", command, ego_status, top_k,
                   expert_mask, execution: str = "sparse", trace: str | None = None) -> PlanStep:
    """:meth:`PrismAD.plan_step` on perception outputs (a :class:`Perception`, or a mapping of
    its field names, as the tests build them)."""
    p = perception if isinstance(perception, Perception) else Perception(
        **{k: perception[k] for k in PERCEPTION_KEYS})
    det = {"feature": p.det_feature, "embed": p.det_embed, "conf": p.det_conf,
           "anchor": p.det_anchor, "logits": p.det_logits, "slot": p.det_slot}
    map_ = {"feature": p.map_feature, "embed": p.map_embed, "conf": p.map_conf}
    st = {"agent_hist": p.agent_hist, "agent_hist_mask": p.agent_hist_mask,
          "ego_hist": p.ego_hist, "ego_hist_mask": p.ego_hist_mask, "ego_motion": p.ego_motion}
    return model.plan_step(det, map_, p.ego_token, st, command, ego_status, top_k, expert_mask,
                           execution, trace)


def sanitize_state(state: dict, valid: torch.Tensor) -> dict:
    """Rows without a valid state see zeros (never their possibly-NaN contents)."""
    out = {}
    for name, v in state.items():
        if name == "valid":
            out[name] = valid
            continue
        m = valid.view((-1,) + (1,) * (v.dim() - 1))
        out[name] = (v & m) if v.dtype == torch.bool else torch.where(m, v, torch.zeros_like(v))
    ident = torch.eye(4, dtype=out["ego2world"].dtype, device=valid.device).expand_as(out["ego2world"])
    out["ego2world"] = torch.where(valid[:, None, None], out["ego2world"], ident)
    return out


def _history(hist, hist_mask, slot):
    """Past features of instances by bank slot: hist [B, T, Nt, D], slot [B, K] (-1: none)."""
    has = slot >= 0
    idx = slot.clamp(min=0)
    b, t = hist.shape[:2]
    k = idx.shape[1]
    gathered = torch.gather(hist, 2, idx[:, None, :, None].expand(b, t, k, hist.shape[-1]))
    mask = torch.gather(hist_mask, 2, idx[:, None, :].expand(b, t, k)) & has[:, None]
    gathered = torch.where(mask[..., None], gathered, torch.zeros_like(gathered))
    return gathered, mask


def default_motion_anchors(cfg: ModelConfig) -> torch.Tensor:
    """[classes, modes, steps, 2] agent-frame anchors until k-means from data replace them:
    straight, gently left and right at a few speeds."""
    p = cfg.planner
    t = torch.arange(1, p.motion_steps + 1, dtype=torch.float32) * 0.5
    speeds = [0.0, 3.0, 8.0, 8.0, 8.0, 13.0][: p.motion_modes]
    curv = [0.0, 0.0, 0.0, 0.05, -0.05, 0.0][: p.motion_modes]
    modes = torch.stack([_arc(v, k, t) for v, k in zip(speeds, curv)])
    return modes[None].repeat(cfg.num_det_classes, 1, 1, 1).contiguous()


def default_plan_anchors(cfg: ModelConfig) -> torch.Tensor:
    """[commands, modes, steps, 2]: right turns, left turns, straight at six speeds."""
    p = cfg.planner
    t = torch.arange(1, p.plan_steps + 1, dtype=torch.float32) * 0.5
    speeds = [1.0 + 11.0 * i / max(p.plan_modes - 1, 1) for i in range(p.plan_modes)]
    per_cmd = []
    for k in (-0.12, 0.12, 0.0):  # RIGHT, LEFT, STRAIGHT (y left)
        per_cmd.append(torch.stack([_arc(v, k * 6.0 / max(v, 6.0), t) for v in speeds]))
    return torch.stack(per_cmd).contiguous()


def default_plan_noise(cfg: ModelConfig) -> torch.Tensor:
    """[commands, modes, steps, 2] standard normal noise from ``planner.diffusion.seed``."""
    p = cfg.planner
    g = torch.Generator(device="cpu").manual_seed(int(p.diffusion.seed))
    noise = torch.randn((p.num_commands, p.plan_modes, p.plan_steps, 2), generator=g, device="cpu")
    return noise.to(torch.empty(0).device)


def _arc(speed: float, curvature: float, t: torch.Tensor) -> torch.Tensor:
    s = speed * t
    if abs(curvature) < 1e-9:
        return torch.stack([s, torch.zeros_like(s)], -1)
    r = 1.0 / curvature
    phi = s / r
    return torch.stack([r * torch.sin(phi), r * (1 - torch.cos(phi))], -1)


def count_parameters(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())

