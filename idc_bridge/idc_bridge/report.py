"""Pictures of a closed-loop episode: time series (seed paper Fig. 6) and an animation of the intersection."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.transforms import Affine2D  # noqa: E402

from idc_planning.path import Path as RefPath  # noqa: E402
from idc_planning.plotting import draw_paths, draw_scenario  # noqa: E402
from idc_planning.scenario import Scenario  # noqa: E402

from .episode_log import EpisodeLog  # noqa: E402

SHIELD_LEVEL = {"pass": 0, "disabled": 0, "corrected": 1, "fallback": 2, "stop": 3}


def plot_episode(log: EpisodeLog, out: Path) -> Path:
    """Speed, selected path, shield activity, steering and acceleration over time."""
    t = np.asarray(log.t)
    ego = np.asarray(log.ego)
    cmd = np.asarray(log.command)
    raw = np.asarray(log.raw_action)
    fig, ax = plt.subplots(5, 1, figsize=(8, 10), sharex=True)
    ax[0].plot(t, ego[:, 2], label="v_lon")
    ax[0].set_ylabel("speed [m/s]")
    red = np.asarray([s != "green" for s in log.light])
    ax[0].fill_between(t, 0, ego[:, 2].max() + 1, where=red, color="red", alpha=0.1, label="ego light not green")
    ax[0].legend(fontsize=7)
    vals = np.asarray(log.values, dtype=float)
    for k in range(vals.shape[1]):
        ax[1].plot(t, vals[:, k], lw=1, label=f"value of candidate {k}")
    ax[1].set_ylabel("critic value")
    ax[1].legend(fontsize=7)
    ax[2].step(t, log.chosen, where="post")
    ax[2].set_ylabel("selected path")
    ax[3].step(t, [SHIELD_LEVEL.get(s, 3) for s in log.shield], where="post", color="tab:orange")
    ax[3].set_yticks([0, 1, 2, 3], ["pass", "corrected", "fallback", "stop"])
    ax[3].set_ylabel("shield")
    ax[4].plot(t, cmd[:, 0], label="steering (safe) [rad]")
    ax[4].plot(t, raw[:, 0], "--", lw=0.8, label="steering (actor) [rad]")
    ax[4].plot(t, cmd[:, 1], label="acceleration (safe) [m/s^2]")
    ax[4].plot(t, raw[:, 1], "--", lw=0.8, label="acceleration (actor) [m/s^2]")
    ax[4].set_xlabel("time [s]")
    ax[4].legend(fontsize=7, ncol=2)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"{log.task}: {log.outcome} after {log.steps * 0.1:.1f} s")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def animate_episode(
    log: EpisodeLog,
    scenario: Scenario,
    paths: Sequence[RefPath],
    out: Path,
    every: int = 2,
    extent: float = 45.0,
    length: float = 4.8,
    width: float = 2.0,
) -> Path:
    """GIF of the intersection: candidates, the selected one, the ego and the surrounding vehicles."""
    fig, ax = plt.subplots(figsize=(6, 6))
    draw_scenario(ax, scenario)
    draw_paths(ax, paths, alpha=0.35)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ego_patch = Rectangle((-length / 2, -width / 2), length, width, fc="tab:red", ec="k", zorder=6)
    ax.add_patch(ego_patch)
    (sel_line,) = ax.plot([], [], color="tab:red", lw=2.0, zorder=4)
    others: list[Rectangle] = []
    title = ax.set_title("")
    frames = list(range(0, len(log.t), every))

    def draw(i):
        x, y, _, _, phi, _ = log.ego[i]
        ego_patch.set_transform(Affine2D().rotate(phi).translate(x, y) + ax.transData)
        p = paths[log.chosen[i]] if 0 <= log.chosen[i] < len(paths) else None
        if p is not None:
            sel_line.set_data(p.xy[:, 0], p.xy[:, 1])
        veh = log.vehicles[i] if i < len(log.vehicles) else np.zeros((0, 3))
        while len(others) < len(veh):
            r = Rectangle((-length / 2, -width / 2), length, width, fc="tab:blue", ec="k", zorder=5)
            ax.add_patch(r)
            others.append(r)
        for j, r in enumerate(others):
            if j < len(veh):
                r.set_visible(True)
                r.set_transform(Affine2D().rotate(veh[j, 2]).translate(veh[j, 0], veh[j, 1]) + ax.transData)
            else:
                r.set_visible(False)
        title.set_text(
            f"t = {log.t[i]:.1f} s  v = {log.ego[i][2]:.1f} m/s  light {log.light[i]}  shield {log.shield[i]}"
        )
        return [ego_patch, sel_line, title, *others]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    anim.save(out, writer=PillowWriter(fps=max(1, int(10 / every))))
    plt.close(fig)
    return out
