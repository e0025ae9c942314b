"""The paper's simulation experiments, one command each, and the report that gathers them.

``python -m idc_training experiment exp1 --task left --seed 0 --out R/exp1``
    Exp. 1 (paper Fig. 6 a-d): IDC and Ipopt MPC drive the same episode (same SUMO seed and ego start);
    steering, acceleration, chosen path and compute time per step in one PNG, stats in ``exp1.json``.
``python -m idc_training experiment exp2 --episodes 100 --mpc-episodes 10 --controllers idc,mpc,rule --out R/exp2``
    Exp. 2 (Table IV, Fig. 7): :func:`evaluate.evaluate` per controller, one table with a column per
    controller and the paper's numbers beside it, box plots of the compute time per step.
``python -m idc_training experiment noise --task left --episodes 20 --levels 0-6 --out R/noise``
    Robustness (Table V, Fig. 9): IDC at observation-noise levels 0..6; box plots of lateral velocity, yaw
    rate, steering and acceleration per level, success and collisions per level.
``python -m idc_training experiment exp3 --episodes 20 --seed 0 --out R/exp3``
    Exp. 3 (distributed control): several egos, each with its own tracker, in one SUMO
    (:func:`multi_ego.run_multi_ego`); collisions among egos and with traffic, success, time to pass.
``python -m idc_training experiment report --results R --out docs/RESULTS.md``
    The report of whatever is under ``R`` (``exp1/``, ``exp2/``, ``noise/``, and ``exp3/summary.json``
    of the multi-ego experiment): tables, figures copied to ``docs/results/``, the paper's numbers, the
    commands, date, commit, episode counts and the goals of issue 6, met or not and by how much.

``make results`` runs them all. ``experiment optimality`` (:mod:`.optimality`) compares the critic and the
actor with Ipopt's optimum on the same states.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import subprocess
import textwrap
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from idc_planning.resources import DEFAULT_SCENARIO, resolve_config  # noqa: E402

from .evaluate import (
    EPISODE_STEPS,
    NOISE_OTHER_PHI_DEG,
    NOISE_OTHER_XYV,
    NOISE_P,
    NOISE_PHI_DEG,  # noqa: E402
    TABLE_ROWS,
    aggregate,
    evaluate,
    format_metric,
    make_controller,
)

DT = 0.1  # [s] per step
# Paper Table IV (100 simulated runs).
PAPER_TABLE_IV = {
    "paper IDC": {
        "compute_ms_upper_quantile": 5.81,
        "compute_ms_std": 0.60,
        "comfort_index": 1.84,
        "time_to_pass_mean_s": 7.86,
        "time_to_pass_std_s": 3.52,
        "collisions": 0,
        "failures": 0,
        "red_light_violations": 0,
    },
    "paper rule-based (A* + PID)": {
        "compute_ms_upper_quantile": 73.99,
        "compute_ms_std": 36.59,
        "comfort_index": 1.41,
        "time_to_pass_mean_s": 24.4,
        "time_to_pass_std_s": 16.48,
        "collisions": 0,
        "failures": 13,
        "red_light_violations": 0,
    },
    "paper model-free RL (SAC)": {
        "compute_ms_upper_quantile": 4.91,
        "compute_ms_std": 0.65,
        "comfort_index": 3.21,
        "time_to_pass_mean_s": 6.73,
        "time_to_pass_std_s": 3.32,
        "collisions": 31,
        "failures": 0,
        "red_light_violations": 17,
    },
}
# Issue 6: IDC, 100 episodes per task at 800 veh/h/lane.
GOAL_EPISODES, GOAL_FLOW = 100, 800.0
NOISE_PANELS = (
    ("v_lat", "lateral velocity [m/s]"),
    ("yaw_rate", "yaw rate [rad/s]"),
    ("steering", "steering angle [rad]"),
    ("a_lon", "acceleration [m/s^2]"),
)


# ----------------------------------------------------------------------------------------------- helpers


def read_records(folder: Path) -> list[dict]:
    """The episode records :func:`evaluate.evaluate` wrote to ``folder/episodes.jsonl``."""
    path = folder / "episodes.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no episode records")
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def git_commit() -> str:
    try:
        r = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return r.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def meta(command: str) -> dict:
    return {"command": command, "date": now(), "commit": git_commit()}


def _load_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _write_json(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data, indent=2))
    return path


def parse_names(text: str, what: str, allowed: Sequence[str] | None = None) -> tuple[str, ...]:
    """``"a,b,c"`` -> ("a", "b", "c"): non-empty, no repeats, each in ``allowed`` when given."""
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise ValueError(f"{what}: empty list {text!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: a name is repeated in {text!r}")
    bad = [n for n in names if allowed is not None and n not in allowed]
    if bad:
        raise ValueError(f"{what}: unknown {bad}; expected some of {list(allowed)}")
    return names


def parse_levels(text: str) -> tuple[int, ...]:
    """Noise levels: ``"0-6"``, ``"0,2,4"`` or a mix; each 0..6, ascending, no repeats."""
    levels: list[int] = []
    try:
        for part in parse_names(text, "--levels"):
            lo, _, hi = part.partition("-")
            levels.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError as exc:
        raise ValueError(f"--levels: expected e.g. 0-6 or 0,3,6, got {text!r} ({exc})") from None
    if not levels or any(not 0 <= x <= 6 for x in levels) or len(set(levels)) != len(levels):
        raise ValueError(f"--levels: need distinct levels within 0..6, got {text!r}")
    return tuple(sorted(levels))


def _load_scenario(name: str, tasks: Sequence[str]):
    from idc_planning.scenario import load_scenario

    scenario = load_scenario(resolve_config(name))
    for t in tasks:
        scenario.task(t)  # clear error for an unknown task
    return scenario


def check_controllers(scenario, controllers: Sequence[str], task: str) -> None:
    """Build each controller once here, so that one this checkout lacks fails now, with its name."""
    for c in controllers:
        try:
            make_controller(c, scenario, task, None)
        except (ValueError, ImportError) as exc:
            raise ValueError(
                f"controller {c!r} is not available in this checkout ({exc}); leave it out of --controllers"
            ) from None


def compute_stats(records: Sequence[dict]) -> dict:
    """Compute-time statistics [ms] and outcomes of episode records (aggregate()'s plus the mean)."""
    a = aggregate(records)
    ms = np.concatenate([np.asarray(r["compute_ms"], float) for r in records])
    return {
        "compute_ms_mean": float(ms.mean()),
        **{k: v for k, v in a.items() if k.startswith("compute_ms")},
        "failures": a["failures"],
        "outcomes": a["outcomes"],
    }


def box_plot(
    groups: Mapping[str, Sequence[dict]], panels: Sequence[tuple[str, str]], out: Path, title: str, log: bool = False
) -> Path:
    """Box plots (paper Fig. 7 / Fig. 9 style): per panel, one box per group of the per-step values
    ``record[key]`` of all the group's episode records; two panels a row."""
    cols = min(2, len(panels))
    rows = math.ceil(len(panels) / cols)
    width = max(6.0, 0.7 * len(groups) + 2) * cols
    fig, axes = plt.subplots(rows, cols, figsize=(width, 3.6 * rows), squeeze=False)
    for ax, (key, label) in zip(axes.flat, panels):
        data = [
            np.concatenate([np.asarray(r[key], float) for r in recs]) if recs else np.array([np.nan])
            for recs in groups.values()
        ]
        ax.boxplot(data, tick_labels=list(groups), flierprops={"markersize": 2, "alpha": 0.4})
        ax.set_ylabel(label)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both" if log else "major")
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(textwrap.fill(title, int(11 * width)), fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------------------------- Exp. 1


def plot_exp1(records: Mapping[str, dict], out: Path, title: str) -> Path:
    """Paper Fig. 6 a-d: front wheel angle, acceleration, chosen path and compute time over time."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for name, r in records.items():
        t = np.arange(len(r["steering"])) * DT
        axes[0, 0].plot(t, r["steering"], label=name)
        axes[0, 1].plot(t, r["a_lon"], label=name)
        axes[1, 0].step(t, r["chosen"], where="post", label=name)
        axes[1, 1].plot(t, r["compute_ms"], lw=0.8, label=name)
    for ax, label in zip(
        axes.flat,
        ("(a) front wheel angle [rad]", "(b) acceleration [m/s^2]", "(c) chosen path", "(d) compute time [ms]"),
    ):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[1, 0].yaxis.get_major_locator().set_params(integer=True)
    axes[1, 1].set_yscale("log")
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def run_exp1(
    scenario: str,
    task: str,
    seed: int,
    out: Path,
    max_steps: int = 200,
    checkpoint: str | None = None,
    command: str = "",
) -> dict:
    """IDC and MPC each drive one episode with the same seed: evaluate() gives both the same SUMO seed and
    ego start. Writes ``idc/``, ``mpc/`` (evaluate's files), ``exp1.png`` and ``exp1.json``."""
    controllers = ("idc", "mpc")
    recs = {}
    for c in controllers:
        evaluate(scenario, [task], c, 1, seed, out / c, checkpoint=checkpoint, max_steps=max_steps)
        recs[c] = read_records(out / c)[0]
    n = min(len(recs[c]["chosen"]) for c in controllers)
    same = np.asarray(recs["idc"]["chosen"][:n]) == np.asarray(recs["mpc"]["chosen"][:n])
    outcome = ", ".join(f"{c.upper()} {recs[c]['outcome']} after {recs[c]['steps'] * DT:.1f} s" for c in controllers)
    title = (
        f"Exp. 1: IDC vs MPC, {task}, seed {seed}, same start; {outcome}\n"
        f"episodes capped at {max_steps} steps ({max_steps * DT:.0f} s): MPC (Ipopt per candidate path) is slow"
    )
    result = {
        "meta": meta(command),
        "scenario": scenario,
        "task": task,
        "seed": seed,
        "max_steps": max_steps,
        "same_start": bool(np.allclose(recs["idc"]["start"], recs["mpc"]["start"])),
        "path_agreement": float(same.mean()) if n else None,
        "common_steps": n,
        "controllers": {
            c: {
                "outcome": recs[c]["outcome"],
                "steps": recs[c]["steps"],
                "time_to_pass_s": recs[c]["time_to_pass_s"],
                **compute_stats([recs[c]]),
            }
            for c in controllers
        },
        "figure": plot_exp1(recs, out / "exp1.png", title).name,
    }
    _write_json(out / "exp1.json", result)
    return result


# ----------------------------------------------------------------------------------------------- Exp. 2


def comparison_table(summaries: Mapping[str, dict], tasks: Sequence[str], paper: bool = True) -> str:
    """Table IV layout: a row per metric (overall, then per task), a column per controller; the paper's
    Table IV columns beside it on the overall rows."""
    ref = PAPER_TABLE_IV if paper else {}
    cols = list(summaries) + list(ref)
    lines = ["| metric | scope | " + " | ".join(cols) + " |", "|---" * (len(cols) + 2) + "|"]
    for label, key, fmt in TABLE_ROWS:
        for scope in ("overall", *tasks):
            cells = [
                format_metric(s["overall"] if scope == "overall" else s["per_task"].get(scope, {}), key, fmt)
                for s in summaries.values()
            ]
            cells += [format_metric(r, key, fmt) if scope == "overall" else "" for r in ref.values()]
            lines.append(f"| {label} | {scope} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_exp2(
    scenario: str,
    tasks: Sequence[str],
    controllers: Sequence[str],
    episodes: int,
    mpc_episodes: int,
    seed: int,
    out: Path,
    workers: int = 1,
    max_steps: int = EPISODE_STEPS,
    command: str = "",
    rule_episodes: int | None = None,
) -> dict:
    """evaluate() per controller into ``out/<controller>/``; ``summary.json``, ``table.md`` and
    ``compute_time.png`` (box plots per controller, log scale) in ``out``. ``mpc_episodes`` and
    ``rule_episodes`` (default ``episodes``) per task for the slow baselines."""
    sc = _load_scenario(scenario, tasks)
    check_controllers(sc, controllers, tasks[0])
    slow = {"mpc": mpc_episodes, "rule": episodes if rule_episodes is None else rule_episodes}
    counts = {c: slow.get(c, episodes) for c in controllers}
    summaries = {
        c: evaluate(scenario, tasks, c, counts[c], seed, out / c, workers=workers, max_steps=max_steps)
        for c in controllers
    }
    records = {c: read_records(out / c) for c in controllers}
    box_plot(
        records,
        [("compute_ms", "compute time per step [ms]")],
        out / "compute_time.png",
        "Exp. 2: compute time per step, all tasks ("
        + ", ".join(f"{c}: {counts[c]}" for c in controllers)
        + " episodes per task)",
        log=True,
    )
    result = {
        "meta": meta(command),
        "scenario": scenario,
        "tasks": list(tasks),
        "controllers": list(controllers),
        "episodes_per_task": counts,
        "seed": seed,
        "max_steps": max_steps,
        "flow_veh_h_lane": sc.spec.traffic.veh_per_hour_per_lane,
        "summaries": summaries,
        "figure": "compute_time.png",
    }
    _write_json(out / "summary.json", result)
    (out / "table.md").write_text(comparison_table(summaries, tasks))
    return result


# ----------------------------------------------------------------------------------------------- robustness


def noise_table(levels: Mapping[str, dict]) -> str:
    """Table V stds and the outcomes per noise level (``levels``: level -> aggregate())."""
    head = (
        "level",
        "delta_p [m]",
        "delta_phi [deg]",
        "others p_x, p_y [m], v [m/s]",
        "others phi [deg]",
        "episodes",
        "success rate",
        "collisions",
        "red-light violations",
        "failures",
        "time to pass [s]",
        "outcomes",
    )
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for lv, s in levels.items():
        L = int(lv)
        cells = [
            str(L),
            f"{NOISE_P[L]:.3f}",
            f"{NOISE_PHI_DEG[L]:.3f}",
            f"{NOISE_OTHER_XYV[L]:.2f}",
            f"{NOISE_OTHER_PHI_DEG[L]:.1f}",
        ]
        cells += [
            format_metric(s, k, f)
            for k, f in (
                ("episodes", "{}"),
                ("success_rate", "{:.2f}"),
                ("collisions", "{}"),
                ("red_light_violations", "{}"),
                ("failures", "{}"),
                ("time_to_pass_mean_s", "{:.2f}"),
            )
        ]
        cells.append(", ".join(f"{k} {n}" for k, n in s.get("outcomes", {}).items()))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_noise(
    scenario: str,
    task: str,
    episodes: int,
    levels: Sequence[int],
    seed: int,
    out: Path,
    workers: int = 1,
    max_steps: int = EPISODE_STEPS,
    checkpoint: str | None = None,
    command: str = "",
) -> dict:
    """IDC under Table V noise, one evaluate() per level into ``out/level<L>/`` with the same seed (same
    traffic seeds and starts); ``summary.json``, ``table.md`` and ``noise_boxes.png`` in ``out``."""
    _load_scenario(scenario, [task])
    summaries = {
        L: evaluate(
            scenario,
            [task],
            "idc",
            episodes,
            seed,
            out / f"level{L}",
            workers=workers,
            checkpoint=checkpoint,
            noise_level=L,
            max_steps=max_steps,
        )
        for L in levels
    }
    box_plot(
        {f"level {L}": read_records(out / f"level{L}") for L in levels},
        NOISE_PANELS,
        out / "noise_boxes.png",
        f"Robustness: IDC, {task}, {episodes} episodes per noise level (Table V)",
    )
    result = {
        "meta": meta(command),
        "scenario": scenario,
        "task": task,
        "episodes": episodes,
        "seed": seed,
        "max_steps": max_steps,
        "levels": {str(L): s["overall"] for L, s in summaries.items()},
        "figure": "noise_boxes.png",
    }
    _write_json(out / "summary.json", result)
    (out / "table.md").write_text(noise_table(result["levels"]))
    return result


# ----------------------------------------------------------------------------------------------- report


def _at_most(value, target: float, unit: str = "") -> tuple[bool, str]:
    if value is None:
        return False, "no value (no passed episode)"
    ok = value <= target
    return ok, f"{value:.2f}{unit}: {'under' if ok else 'over'} by {abs(target - value):.2f}{unit}"


def _zero(value) -> tuple[bool, str]:
    return value == 0, "0" if value == 0 else f"{value}: missed by {value}"


def goals(exp2: dict | None) -> list[tuple[str, str, str]]:
    """Issue 6 goals against Exp. 2's IDC column: (goal, 'met' / 'not met' / 'not run', detail)."""
    names = (
        "setting: >= 100 episodes per task at 800 veh/h/lane",
        "collisions = 0",
        "red-light violations = 0",
        "failures (decision > 1 s) = 0",
        "left turn time to pass (in the junction) <= 7.86 s",
        "comfort index <= 1.84",
    )
    if not exp2 or "idc" not in exp2.get("summaries", {}):
        return [(n, "not run", "Exp. 2 with idc not run") for n in names]
    s = exp2["summaries"]["idc"]
    o = s["overall"]
    per_task = [s["per_task"][t]["episodes"] for t in exp2["tasks"]]
    flow = exp2.get("flow_veh_h_lane")
    all_tasks = {"left", "straight", "right"} <= set(exp2["tasks"])
    checks = [
        (
            min(per_task) >= GOAL_EPISODES and flow == GOAL_FLOW and all_tasks,
            f"{min(per_task)}{'' if min(per_task) == max(per_task) else f'-{max(per_task)}'} episodes per task "
            f"({', '.join(exp2['tasks'])}) at {flow:g} veh/h/lane"
            + ("" if min(per_task) >= GOAL_EPISODES else f": {GOAL_EPISODES - min(per_task)} short"),
        ),
        _zero(o["collisions"]),
        _zero(o["red_light_violations"]),
        _zero(o["failures"]),
    ]
    left = s["per_task"].get("left")
    if left:  # the paper's time to pass the intersection is the time in it (see evaluate); ours from the start too
        ok, detail = _at_most(left.get("junction_time_mean_s"), 7.86, " s")
        start = left.get("time_to_pass_mean_s")
        checks.append((ok, detail + (f" (from the start: {start:.2f} s)" if start is not None else "")))
    else:
        checks.append((None, "left not run"))
    ok, detail = _at_most(o.get("comfort_index"), 1.84)
    if o.get("comfort_index_commanded") is not None:  # the commanded acceleration's, for comparison
        detail += f" (of the commanded acceleration: {o['comfort_index_commanded']:.2f})"
    checks.append((ok, detail))
    return [(n, "not run" if ok is None else "met" if ok else "not met", d) for n, (ok, d) in zip(names, checks)]


def _figure(src: Path, figdir: Path, name: str, report: Path) -> str:
    """Copy a figure into ``figdir`` and return its markdown image link relative to the report."""
    figdir.mkdir(parents=True, exist_ok=True)
    dst = figdir / name
    shutil.copyfile(src, dst)
    return f"![{name}]({os.path.relpath(dst, report.parent)})"


def _not_run(command: str) -> list[str]:
    return [f"not run (run `{command}`)", ""]


#: what Exp. 1's two-drive comparison does not show, and where the same-state comparison is
EXP1_CAVEAT = (
    "These are two drives: once their trajectories part, their states differ, and this MPC solves the "
    "baseline's OCP (horizon 25, constant-speed prediction of the others, no lateral-acceleration "
    "weight), not the one GEP was trained on. How close the critic and the actor are to Ipopt's optimum "
    "of the training OCP on the same states, per task and path: [OPTIMALITY.md](OPTIMALITY.md) (`python "
    "-m idc_training experiment optimality`)."
)


def _section_exp1(r: dict | None, folder: Path, fig: Callable[[Path, str], str]) -> list[str]:
    lines = ["## Exp. 1: IDC vs MPC on the same episode (paper Fig. 6)", ""]
    if r is None:
        return lines + _not_run("python -m idc_training experiment exp1 --task left --out R/exp1")
    agree = r["path_agreement"]
    lines += [
        f"Task {r['task']}, seed {r['seed']}, one episode each from the same start "
        f"(same start: {'yes' if r['same_start'] else 'NO'}), capped at {r['max_steps']} steps "
        f"({r['max_steps'] * DT:.0f} s) because MPC is slow. Same path chosen in "
        + (f"{100 * agree:.0f} %" if agree is not None else "-")
        + f" of the {r['common_steps']} common steps.",
        "",
        EXP1_CAVEAT,
        "",
        "| controller | outcome | steps | compute mean [ms] | p50 [ms] | upper quantile [ms] | p99 [ms] | "
        "max [ms] | std [ms] |",
        "|---" * 9 + "|",
    ]
    for c, s in r["controllers"].items():
        lines.append(
            f"| {c} | {s['outcome']} | {s['steps']} | "
            + " | ".join(
                f"{s[k]:.2f}"
                for k in (
                    "compute_ms_mean",
                    "compute_ms_p50",
                    "compute_ms_upper_quantile",
                    "compute_ms_p99",
                    "compute_ms_max",
                    "compute_ms_std",
                )
            )
            + " |"
        )
    return lines + ["", fig(folder / r["figure"], "exp1.png"), ""]


def _section_exp2(r: dict | None, folder: Path, fig: Callable[[Path, str], str]) -> list[str]:
    lines = ["## Exp. 2: driving performance (paper Table IV, Fig. 7)", ""]
    if r is None:
        return lines + _not_run("python -m idc_training experiment exp2 --out R/exp2")
    lines += [
        "Episodes per task: "
        + ", ".join(f"{c} {n}" for c, n in r["episodes_per_task"].items())
        + f"; tasks {', '.join(r['tasks'])}; {r['flow_veh_h_lane']:g} veh/h per lane; at most "
        f"{r['max_steps']} steps ({r['max_steps'] * DT:.0f} s) an episode; seed {r['seed']}. Time to pass is "
        "over the passed episodes; success = passed the junction within the step limit. The paper's "
        "columns are its Table IV (100 runs; its rule-based baseline is A* + PID, our `rule` is this "
        "stack's own, `idc_training/rule_based.py`).",
        "",
        comparison_table(r["summaries"], r["tasks"]),
        fig(folder / r["figure"], "exp2_compute_time.png"),
        "",
    ]
    return lines


def _section_noise(r: dict | None, folder: Path, fig: Callable[[Path, str], str]) -> list[str]:
    lines = ["## Robustness to observation noise (paper Table V, Fig. 9)", ""]
    if r is None:
        return lines + _not_run("python -m idc_training experiment noise --task left --out R/noise")
    lines += [
        f"IDC, task {r['task']}, {r['episodes']} episodes per level, the same seeds at every level.",
        "",
        noise_table(r["levels"]),
        fig(folder / r["figure"], "noise_boxes.png"),
        "",
    ]
    return lines


def _section_exp3(r: dict | None, folder: Path, fig: Callable[[Path, str], str]) -> list[str]:
    lines = ["## Exp. 3: several egos driven by IDC at once (paper Exp. 3, distributed control)", ""]
    if r is None:
        return lines + _not_run("python -m idc_training experiment exp3 --out R/exp3")
    keys = (
        ("episodes", "{}"),
        ("egos_per_episode", "{}"),
        ("success_rate", "{:.2f}"),
        ("collisions_among_egos", "{}"),
        ("collisions_with_traffic", "{}"),
    )
    lines += [
        "| " + " | ".join(k.replace("_", " ") for k, _ in keys) + " |",
        "|---" * len(keys) + "|",
        "| " + " | ".join(format_metric(r, k, f) for k, f in keys) + " |",
        "",
    ]
    return lines + [fig(p, f"exp3_{p.name}") for p in sorted(folder.glob("*.png"))] + [""]


def build_report(results: Path, out: Path, command: str = "") -> Path:
    """docs/RESULTS.md from the experiment folders present under ``results``."""
    if not results.is_dir():
        raise FileNotFoundError(f"{results}: no results folder")
    figdir = out.parent / "results"

    def fig(src: Path, name: str) -> str:
        return _figure(src, figdir, name, out)

    found = {
        k: _load_json(results / k / f)
        for k, f in (
            ("exp1", "exp1.json"),
            ("exp2", "summary.json"),
            ("noise", "summary.json"),
            ("exp3", "summary.json"),
        )
    }
    exp2 = found["exp2"]
    idc_counts = (
        [exp2["summaries"]["idc"]["per_task"][t]["episodes"] for t in exp2["tasks"]]
        if exp2 and "idc" in exp2["summaries"]
        else []
    )
    lines = [
        "# Results: the paper's experiments in this stack",
        "",
        f"Generated {now()} at commit `{git_commit()}` from the outputs under `{results}`. `make results` "
        "reruns every experiment and this report (counts: `RESULTS_EPISODES`, `RESULTS_MPC_EPISODES`, "
        "`RESULTS_NOISE_EPISODES`).",
        "",
    ]
    if not idc_counts or min(idc_counts) < GOAL_EPISODES:
        lines += [
            f"**Preliminary run:** IDC episodes per task {idc_counts or 'none'}, not the {GOAL_EPISODES} "
            "the goals ask for. Compute times are measured on a 2-core CPU shared with other jobs.",
            "",
        ]
    lines += ["## Goals of issue 6 (IDC, Exp. 2)", "", "| goal | status | measured |", "|---|---|---|"]
    lines += [f"| {g} | {st} | {d} |" for g, st, d in goals(exp2)]
    lines += ["", "## Commands", "", "```bash"]
    lines += (
        [
            f"{r['meta']['command']}   # {r['meta']['date']}, commit {r['meta']['commit']}"
            for r in found.values()
            if r and "meta" in r
        ]
        + ([command] if command else [])
        + ["```", ""]
    )
    for section, key in (
        (_section_exp1, "exp1"),
        (_section_exp2, "exp2"),
        (_section_noise, "noise"),
        (_section_exp3, "exp3"),
    ):
        lines += section(found[key], results / key, fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines).rstrip() + "\n")
    return out


# ----------------------------------------------------------------------------------------------- CLI


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v

    return parse


def command_line(args: argparse.Namespace) -> str:
    """The resolved command line of an ``experiment`` subcommand (what the outputs record)."""
    parts = ["python -m idc_training experiment", args.experiment]
    for k, v in vars(args).items():
        if k in ("func", "command", "experiment") or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        parts.append(flag if v is True else f"{flag} {shlex.quote(str(v))}")
    return " ".join(parts)


def cmd_experiment(args) -> int:
    cmd = command_line(args)
    if args.experiment == "exp1":
        r = run_exp1(args.scenario, args.task, args.seed, Path(args.out), args.max_steps, args.checkpoint, cmd)
        print(json.dumps(r["controllers"], indent=2))
        print(f"wrote {Path(args.out) / 'exp1.json'} and {Path(args.out) / r['figure']}")
    elif args.experiment == "exp2":
        sc = _load_scenario(args.scenario, ())
        r = run_exp2(
            args.scenario,
            parse_names(args.tasks, "--tasks", sc.task_names),
            parse_names(args.controllers, "--controllers"),
            args.episodes,
            args.mpc_episodes,
            args.seed,
            Path(args.out),
            args.workers,
            args.max_steps,
            cmd,
            args.rule_episodes,
        )
        print((Path(args.out) / "table.md").read_text())
        print(f"wrote {Path(args.out) / 'summary.json'} and {Path(args.out) / r['figure']}")
    elif args.experiment == "exp3":
        r = run_exp3(args)
        print(json.dumps({k: v for k, v in r.items() if k != "settings"}, indent=2))
        print(f"wrote {Path(args.out) / 'summary.json'}")
    elif args.experiment == "noise":
        r = run_noise(
            args.scenario,
            args.task,
            args.episodes,
            parse_levels(args.levels),
            args.seed,
            Path(args.out),
            args.workers,
            args.max_steps,
            args.checkpoint,
            cmd,
        )
        print((Path(args.out) / "table.md").read_text())
        print(f"wrote {Path(args.out) / 'summary.json'} and {Path(args.out) / r['figure']}")
    else:
        print(f"wrote {build_report(Path(args.results), Path(args.out), cmd)}")
    return 0


def run_exp3(args: argparse.Namespace) -> dict:
    """Exp. 3 with the options of ``experiment exp3`` (:func:`add_exp3_arguments`); returns the summary."""
    from dataclasses import replace

    from .config import EnvSettings
    from .multi_ego import MultiEgoSettings, run_multi_ego

    env = EnvSettings(warm_up_s=args.warm_up, max_episode_steps=args.max_steps, flow_scale=args.flow_scale)
    settings = replace(MultiEgoSettings(), env=env, plot_episode=args.plot_episode)
    egos = list(parse_names(args.egos, "--egos")) if args.egos else None
    return run_multi_ego(
        args.scenario, egos, args.episodes, args.seed, Path(args.out), settings, tracker_params=args.tracker_params
    )


def add_exp3_arguments(p: argparse.ArgumentParser) -> None:
    """The options of Exp. 3 (``experiment exp3`` and its deprecated top-level spelling ``exp3``)."""
    p.add_argument(
        "--episodes", type=_int_at_least(1), default=10, help="episodes, all egos at once (default: %(default)s)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--egos",
        help="comma-separated '<arm>.<task>' (default: south.left,south.straight,"
        "south.right,north.left,north.straight,west.right)",
    )
    p.add_argument("--warm-up", type=float, default=60.0, help="traffic warm-up [s] (default: %(default)s)")
    p.add_argument(
        "--max-steps",
        type=_int_at_least(1),
        default=EPISODE_STEPS,
        help="steps of 0.1 s per episode (default: %(default)s, two signal cycles)",
    )
    p.add_argument("--flow-scale", type=float, default=1.0, help="factor on the scenario's flows")
    p.add_argument("--plot-episode", type=int, default=0, help="episode drawn to trajectories.png")
    p.add_argument(
        "--tracker-params",
        default=None,
        help="tracker parameter file (e.g. config/tracker.yaml) every ego's tracker uses (default: built-in)",
    )
    p.add_argument("--scenario", default=DEFAULT_SCENARIO)
    p.add_argument("--out", required=True, help="output folder")


def add_experiment_parser(sub):
    """The ``experiment`` subcommand of ``python -m idc_training``; returns its subparsers (more experiments)."""
    ex = sub.add_parser(
        "experiment",
        help="the paper's experiments (exp1, exp2, exp3, noise, optimality) and docs/RESULTS.md (report)",
        description="The paper's simulation experiments, one command each; `report` gathers "
        "their outputs into docs/RESULTS.md. `make results` runs them all.",
    )
    ex.set_defaults(func=cmd_experiment)
    es = ex.add_subparsers(dest="experiment", required=True)

    def common(p, task: bool = True, max_steps: int = EPISODE_STEPS, episodes: tuple[int, str] | None = None):
        p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML or name (default: %(default)s)")
        p.add_argument("--seed", type=int, default=0, help="SUMO and start-state seed (default: %(default)s)")
        p.add_argument(
            "--max-steps",
            type=_int_at_least(10),
            default=max_steps,
            help="episode step limit, 0.1 s each (default: %(default)s)",
        )
        p.add_argument("--out", required=True, help="output folder")
        if task:
            p.add_argument("--task", default="left", help="task of the scenario (default: %(default)s)")
            p.add_argument("--checkpoint", help="IDC checkpoint (default: config/models/<task>.pt)")
        if episodes:
            p.add_argument(
                "--episodes",
                type=_int_at_least(1),
                default=episodes[0],
                help=f"episodes {episodes[1]} (default: %(default)s)",
            )
            p.add_argument(
                "--workers",
                type=_int_at_least(1),
                default=1,
                help="worker processes, one SUMO each (default: %(default)s)",
            )

    e1 = es.add_parser(
        "exp1",
        help="Exp. 1: IDC and MPC drive the same episode; actions, path, compute time",
        description="IDC and Ipopt MPC each drive one episode from the same start in the same "
        "SUMO traffic seed. Writes exp1.png (paper Fig. 6 a-d) and exp1.json.",
    )
    common(e1, max_steps=200)
    e2 = es.add_parser(
        "exp2",
        help="Exp. 2: Table IV metrics per controller, compute-time box plots",
        description="Closed-loop episodes per controller and task (evaluate), one table in the "
        "paper's Table IV layout with its numbers beside ours, and box plots of the "
        "compute time per step (paper Fig. 7).",
    )
    common(e2, task=False, episodes=(100, "per task"))
    e2.add_argument(
        "--rule-episodes",
        type=_int_at_least(1),
        help="episodes per task for rule, whose left-turn episodes mostly run the full two cycles at "
        "~13 s each (default: --episodes)",
    )
    e2.add_argument(
        "--mpc-episodes",
        type=_int_at_least(1),
        default=10,
        help="episodes per task for mpc, which takes ~0.1-0.5 s a step (default: %(default)s)",
    )
    e2.add_argument(
        "--controllers",
        default="idc,mpc,rule",
        help="comma-separated: idc, idc-noshield, mpc, rule, sac (default: %(default)s)",
    )
    e2.add_argument("--tasks", default="left,straight,right", help="comma-separated (default: %(default)s)")
    x3 = es.add_parser(
        "exp3",
        help="Exp. 3, distributed control: several egos with their own trackers in one "
        "SUMO; collisions, success, time to pass to summary.json",
        description="Several egos, each driven by its own IDC tracker (a south-arm model run on "
        "another arm in a rotated frame), in the same SUMO traffic. Writes "
        "summary.json, episodes.jsonl and trajectories.png.",
    )
    add_exp3_arguments(x3)
    no = es.add_parser(
        "noise",
        help="robustness: IDC at observation-noise levels 0..6 (Table V, Fig. 9)",
        description="IDC episodes at each Table V noise level with the same seeds; box plots of "
        "lateral velocity, yaw rate, steering and acceleration per level, and a table "
        "of success and collisions per level.",
    )
    common(no, episodes=(20, "per noise level"))
    no.add_argument("--levels", default="0-6", help="noise levels, e.g. 0-6 or 0,3,6 (default: %(default)s)")
    rp = es.add_parser(
        "report",
        help="write docs/RESULTS.md from the experiment outputs",
        description="Reads exp1/, exp2/, noise/ and exp3/summary.json under --results (what is "
        "missing is reported as not run), copies the figures next to --out in "
        "results/ and writes the report with the goals of issue 6.",
    )
    rp.add_argument("--results", required=True, help="folder holding exp1/, exp2/, noise/, exp3/")
    rp.add_argument("--out", default="docs/RESULTS.md", help="report file (default: %(default)s)")
    return es
