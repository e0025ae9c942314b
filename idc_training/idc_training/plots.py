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
    for ax, key, label in zip(
        axes,
        ("J_actor", "J_penalty", "J_critic", "rho"),
        ("policy cost J_actor", "penalty J_penalty", "critic loss J_critic", "penalty factor rho"),
    ):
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


def plot_closed_loop(evaluations: list[Path], out: Path) -> Path:
    """Outcome rates of ``evaluate`` folders against the training wall time of the model each one drove (issue 3's
    "collision rate against wall-clock time"): one line per controller, seed and task, through the folders'
    models in wall-time order; a point is labelled with its model's iteration. The folders' ``summary.json``
    must name their models (``models``, which ``evaluate`` writes for checkpoint controllers)."""
    series: dict[tuple, list[tuple[float, int, dict]]] = {}
    for folder in evaluations:
        path = Path(folder) / "summary.json"
        if not path.exists():
            raise FileNotFoundError(f"{path}: not an evaluate folder")
        s = json.loads(path.read_text())
        for task, metrics in s["per_task"].items():
            model = s.get("models", {}).get(task)
            if not model or model.get("wall_time_s") is None:
                raise ValueError(
                    f"{path}: no training wall time for task {task!r} (models.{task}.wall_time_s); "
                    f"evaluate a checkpoint written by train"
                )
            key = (s["controller"], s["seed"], task)
            series.setdefault(key, []).append((model["wall_time_s"] / 60.0, model.get("iteration"), metrics))
    fig, ax = plt.subplots(figsize=(7, 4))
    for (controller, seed, task), points in sorted(series.items()):
        points.sort(key=lambda p: p[0])
        minutes = [p[0] for p in points]
        n = [p[2]["episodes"] for p in points]
        outcomes = [p[2].get("outcomes", {}) for p in points]
        label = f"{task}, {controller}, seed {seed}"
        ax.plot(
            minutes, [o.get("collision", 0) / k for o, k in zip(outcomes, n)], marker="o", label=f"collisions ({label})"
        )
        ax.plot(
            minutes,
            [o.get("off_road", 0) / k for o, k in zip(outcomes, n)],
            marker="^",
            ls="--",
            label=f"off road ({label})",
        )
        for minute, it, _ in points:
            if it is not None:
                ax.annotate(f"{it}", (minute, 0), textcoords="offset points", xytext=(0, -14), ha="center", fontsize=6)
    ax.axhline(0.05, color="grey", lw=0.8, ls=":", label="5 %")
    ax.set_xlabel("training wall time of the model [min]  (iteration below each point)")
    ax.set_ylabel("fraction of evaluation episodes")
    ax.set_ylim(bottom=-0.05)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
