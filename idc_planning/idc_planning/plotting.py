"""Matplotlib drawing of a scenario and its candidate paths (PNG for the CLI, base layer for animations)."""

from __future__ import annotations

from pathlib import Path as FsPath
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from .path import Path  # noqa: E402
from .scenario import Scenario  # noqa: E402


def draw_scenario(ax, scenario: Scenario) -> None:
    """Road surface, lane markings, stop lines and the junction box of ``scenario`` on ``ax``."""
    jx, jy = scenario.spec.junction.x_range_m, scenario.spec.junction.y_range_m
    for lane in scenario.lanes.values():
        left, right = lane.edges()
        ax.add_patch(Polygon(np.vstack([left, right[::-1]]), closed=True, fc="0.82", ec="none", zorder=0))
        for edge in (left, right):
            ax.plot(edge[:, 0], edge[:, 1], color="white", lw=0.6, ls=(0, (4, 4)), zorder=1)
    ax.add_patch(
        Rectangle((jx[0], jy[0]), jx[1] - jx[0], jy[1] - jy[0], fc="0.88", ec="0.3", lw=0.8, ls="--", zorder=0)
    )
    for lane in scenario.lanes.values():
        if lane.inbound:
            n = np.array([-lane.direction[1], lane.direction[0]]) * 0.5 * lane.width_m
            seg = np.stack([lane.end + n, lane.end - n])
            ax.plot(seg[:, 0], seg[:, 1], color="black", lw=2.0, zorder=2)
            ax.annotate(
                "",
                xy=lane.end - 6 * lane.direction,
                xytext=lane.end - 12 * lane.direction,
                arrowprops={"arrowstyle": "->", "color": "0.35", "lw": 0.8},
                zorder=2,
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (east)")
    ax.set_ylabel("y [m] (north)")


def draw_paths(ax, paths: Sequence[Path], **kw) -> None:
    for p in paths:
        ax.plot(p.xy[:, 0], p.xy[:, 1], lw=1.6, label=p.id, zorder=3, **kw)


def render_candidates(
    scenario: Scenario, paths_by_task: Mapping[str, Sequence[Path]], out: str | FsPath, extent_m: float | None = 70.0
) -> FsPath:
    """PNG of the scenario with the candidates of each task, one panel per task. Returns the path."""
    out = FsPath(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = len(paths_by_task)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 5.4), squeeze=False)
    for ax, (task, paths) in zip(axes[0], paths_by_task.items()):
        draw_scenario(ax, scenario)
        draw_paths(ax, paths)
        ax.set_title(f"{scenario.name}: {task}")
        if extent_m is not None:
            ax.set_xlim(-extent_m, extent_m)
            ax.set_ylim(-extent_m, extent_m)
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
