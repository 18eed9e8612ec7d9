"""The paper's Fig. 2: a t-SNE of the three experts' output ego (plan) tokens, with numbers.

Each expert's ego query after its layers (``ego_feat``, the token its plan decoder reads) is
collected on every frame of a split, the experts run densely (each on every frame, whatever the
router picks) and the temporal state carried as in evaluation. The t-SNE (scikit-learn, the
``tsne`` extra) is drawn coloured by expert and, in a second panel, by scenario type of the
frame: hazard, must-slow, turning (a left/right command) or other, in that priority. The
separation is also a number: the silhouette score per expert (mean silhouette of that expert's
points, labelled by expert; in [-1, 1], higher is better separated), computed in the tokens'
own space (Euclidean) and in the 2-D embedding, plus, per expert, the silhouette of its tokens
labelled by scenario type (does an expert's token tell the scenarios apart).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prismad.config import EXPERT_NAMES

SCENARIOS = ("hazard", "must-slow", "turning", "other")
_SCENARIO_COLOURS = ("#d03030", "#e09020", "#3070d0", "#a0a0a0")
_EXPERT_COLOURS = ("#d04040", "#3a8f3a", "#4060c0")
_MARKERS = ("o", "s", "^")


def scenario_types(gt: dict) -> np.ndarray:
    """Per frame index into SCENARIOS: hazard > must-slow > turning (command 0/1) > other."""
    n = len(gt["command"])
    out = np.full(n, SCENARIOS.index("other"), np.int64)
    turning = np.asarray(gt["command"]) != 2
    for name, flag in (("turning", turning), ("must-slow", gt["must_slow"]), ("hazard", gt["hazard"])):
        out[np.asarray(flag, bool)] = SCENARIOS.index(name)
    return out


def collect_expert_tokens(model, dataset, max_scenes: int | None = None, progress: bool = True) -> dict:
    """``tokens`` float32 [3, N, D] (each expert's output ego token per frame) and the frames'
    dataset ``index`` [N], in index order."""
    import torch

    from prismad.sequences import run_sequences

    scenes = dataset.scene_frames[:max_scenes] if max_scenes else None
    tokens, index = [], []
    model.eval()
    with torch.no_grad():
        for slots, _, _, _, aux in run_sequences(model, dataset, top_k=3, execution="dense",
                                                 scenes=scenes, progress=progress, desc="tokens"):
            experts = aux["experts"]
            if len(experts) != len(EXPERT_NAMES) or any(e is None for e in experts):
                raise ValueError("the t-SNE needs the three experts' tokens: a stage-2 or "
                                 "stage-3 model")
            tokens.append(torch.stack([e["ego_feat"] for e in experts]).float().cpu().numpy())
            index.extend(s.index for s in slots)
    tokens = np.concatenate(tokens, 1)
    order = np.argsort(index, kind="stable")
    return {"tokens": tokens[:, order], "index": np.asarray(index)[order]}


def _per_label(values: np.ndarray, labels: np.ndarray, names) -> dict:
    out = {name: round(float(values[labels == k].mean()), 4) for k, name in enumerate(names)
           if (labels == k).any()}
    out["all"] = round(float(values.mean()), 4)
    return out


def expert_tsne(tokens: np.ndarray, scenario: np.ndarray, max_frames: int = 600,
                perplexity: float = 30.0, seed: int = 0) -> dict:
    """t-SNE of ``tokens`` [3, N, D] on at most ``max_frames`` frames (evenly spaced), and the
    silhouette scores (see the module docstring)."""
    from sklearn.manifold import TSNE
    from sklearn.metrics import silhouette_samples, silhouette_score

    n_experts, n, d = tokens.shape
    pick = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
    x = tokens[:, pick].reshape(-1, d).astype(np.float64)
    expert = np.repeat(np.arange(n_experts), len(pick))
    scen = np.tile(scenario[pick], n_experts)
    perp = float(min(perplexity, max(2.0, (len(x) - 1) / 3.0)))
    emb = TSNE(n_components=2, perplexity=perp, init="pca", learning_rate="auto",
               random_state=seed).fit_transform(x)
    sil = {"tokens": _per_label(silhouette_samples(x, expert), expert, EXPERT_NAMES),
           "embedding": _per_label(silhouette_samples(emb, expert), expert, EXPERT_NAMES)}
    by_scenario = {}
    for k, name in enumerate(EXPERT_NAMES):
        labels = scen[expert == k]
        if len(np.unique(labels)) >= 2:
            by_scenario[name] = round(float(silhouette_score(x[expert == k], labels)), 4)
    counts = {s: int((scenario[pick] == k).sum()) for k, s in enumerate(SCENARIOS)}
    return {"embedding": emb, "expert": expert, "scenario": scen, "frames": int(len(pick)),
            "points": int(len(x)), "perplexity": perp, "silhouette": sil,
            "scenario_silhouette_tokens": by_scenario, "scenario_frames": counts}


def tsne_figure(result: dict, path: str | Path, title: str = "") -> Path:
    """Two panels: points coloured by expert; by scenario type (marker: the expert)."""
    from prismad.eval.plots import _matplotlib

    plt = _matplotlib()
    emb, expert, scen = result["embedding"], result["expert"], result["scenario"]
    sil = result["silhouette"]
    fig, axes = plt.subplots(1, 2, figsize=(11.5, 5.4))
    ax = axes[0]
    for k, name in enumerate(EXPERT_NAMES):
        sel = expert == k
        ax.scatter(emb[sel, 0], emb[sel, 1], s=7, c=_EXPERT_COLOURS[k], alpha=0.7, linewidths=0,
                   label=f"{name} (silhouette {sil['tokens'].get(name, float('nan')):.2f})")
    ax.set_title("by expert", fontsize=10)
    ax.legend(fontsize=8, markerscale=2.5, loc="best")
    ax = axes[1]
    for k, name in enumerate(EXPERT_NAMES):
        for j, sname in enumerate(SCENARIOS):
            sel = (expert == k) & (scen == j)
            if sel.any():
                ax.scatter(emb[sel, 0], emb[sel, 1], s=8, c=_SCENARIO_COLOURS[j], alpha=0.7,
                           marker=_MARKERS[k], linewidths=0,
                           label=sname if k == 0 else None)
    for k, name in enumerate(EXPERT_NAMES):
        ax.scatter([], [], s=14, c="#606060", marker=_MARKERS[k], label=f"({name})")
    ax.set_title("by scenario type (marker: expert)", fontsize=10)
    ax.legend(fontsize=8, markerscale=2.0, loc="best", ncol=2)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title or "t-SNE of the experts' output ego tokens", fontsize=11)
    fig.text(0.5, 0.015, "silhouette by expert, token space: " + ", ".join(
        f"{k} {v:.2f}" for k, v in sil["tokens"].items()) + "   |   t-SNE 2-D: " + ", ".join(
        f"{k} {v:.2f}" for k, v in sil["embedding"].items()), ha="center", fontsize=8.5)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tsne_report(model, dataset, path: str | Path, max_frames: int = 600,
                max_scenes: int | None = None, perplexity: float = 30.0, seed: int = 0,
                title: str = "", progress: bool = True) -> dict:
    """Collect, embed, draw to ``path``; the JSON part of the result (no arrays)."""
    from prismad.eval.evaluate import ground_truth

    rec = collect_expert_tokens(model, dataset, max_scenes, progress)
    gt = ground_truth(dataset, rec["index"])
    res = expert_tsne(rec["tokens"], scenario_types(gt), max_frames, perplexity, seed)
    tsne_figure(res, path, title)
    return {"path": str(path), "frames": res["frames"], "points": res["points"],
            "perplexity": res["perplexity"], "seed": seed, "token_dim": int(rec["tokens"].shape[-1]),
            "silhouette": res["silhouette"],
            "scenario_silhouette_tokens": res["scenario_silhouette_tokens"],
            "scenario_frames": res["scenario_frames"]}
