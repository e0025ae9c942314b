"""Training curves (seed paper Fig. 5 b-d) and evaluation rates of a run folder, as PNG."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _read(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def plot_training(run: Path) -> list[Path]:
    metrics = _read(run / "metrics.jsonl")
    if not metrics:
        raise FileNotFoundError(f"{run / 'metrics.jsonl'}: no training metrics to plot")
    it = [m["iteration"] for m in metrics]
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.6))
    for ax, key, label in zip(axes, ("J_actor", "J_penalty", "J_critic", "rho"),
                              ("policy cost J_actor", "penalty J_penalty", "critic loss J_critic", "penalty factor rho")):
        ax.plot(it, [m[key] for m in metrics], lw=1)
        ax.set_xlabel("iteration")
        ax.set_title(label)
        if key != "rho":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = [run / "training_curves.png"]
    fig.savefig(out[0], dpi=100)
    plt.close(fig)
    evals = _read(run / "eval.jsonl")
    if evals:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for key in ("success_rate", "collision_rate", "off_road_rate", "red_light_rate", "timeout_rate"):
            ax.plot([e["wall_s"] / 60 for e in evals], [e[key] for e in evals], marker="o", label=key)
        ax.set_xlabel("wall time [min]")
        ax.set_ylabel("fraction of evaluation episodes")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        out.append(run / "evaluation.png")
        fig.savefig(out[1], dpi=100)
        plt.close(fig)
    return out
