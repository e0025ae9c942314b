"""Safety scenario suite in the style of the Euro NCAP AEB car-to-car protocols.

``python -m idc_training safety --task {left,straight,right,all} --out DIR [--controller idc|idc-noshield|rule|mpc]``

Every case of :mod:`.safety_cases` (scripted threats, see there for the families, the grid and the
avoidability definition) runs through the evaluation's own loop: :func:`.episode.run_episode` on a
:class:`.env.SamplingEnv` whose traffic is the scripted vehicle instead of SUMO (:class:`ScriptedTraffic`), the
controller built by :func:`.evaluate.make_controller` (IDC from ``config/models/<task>.pt`` with
``config/tracker.yaml``), the ego moved by F_ego and judged by :class:`idc_control.outcome.EpisodeJudge`. A
degraded case wraps the controller (:class:`DegradedInputs`, as :class:`.evaluate.NoisyInputs` does for noise)
so that it is fed what the tracker node would pass on; the judge sees the true motion.

A case succeeds without a collision when the ego passes the task's exit (10 m beyond the exit line, the
evaluation's ``passed``) or, where the threat stands in its path for good, stands still within
``BEHIND_M`` behind it for ``STOP_HOLD_S`` (``stopped``). ``stuck``: the ego stood still for more than
``STUCK_S`` with a clear path (no vehicle within ``CLEAR_M`` that is closing in or standing ahead in its lane).
Time lost: the case's time to pass minus that of the same start without the threat (a baseline run per start).

Writes ``DIR/summary.json`` (schema in docs/SAFETY_SUITE.md), ``DIR/summary.md``, ``DIR/cases.jsonl`` (one
record per case) and ``DIR/<family>.png``. ``--sumo-check`` also runs CCRs cases with a real stopped SUMO
vehicle and compares them with their scripted twins (``DIR/sumo_check.json``).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import platform
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from idc_control.constraints import vehicle_distances
from idc_control.situation import VehicleArrays

from .config import EnvSettings
from .env import SamplingEnv
from .safety_cases import (
    DEGRADATIONS,
    DEGRADED_PERIOD,
    DT,
    FAMILIES,
    FULL_GRID,
    LATE_STEPS,
    QUICK_GRID,
    Case,
    SuiteGrid,
    avoidability,
    suite_cases,
)

CONTROLLERS = ("idc", "idc-noshield", "rule", "mpc")
STANDSTILL_MPS = 0.1  # the ego stands below this speed [m/s]
STOP_HOLD_S = 3.0  # standing this long behind a threat that blocks for good ends the case as ``stopped`` [s]
BEHIND_M = 25.0  # ... within this centre distance, the threat ahead of the ego [m]
CLEAR_M = 25.0  # vehicles nearer than this that close in or stand ahead in the lane obstruct the path [m]
LANE_HALF_M = 3.0  # "in the lane": within this lateral offset in the ego frame [m]
STUCK_S = 5.0  # standing longer than this with a clear path is ``stuck`` [s]
THREAT_ID = "threat"


class ScriptedTraffic:
    """The part of :class:`idc_bridge.sumo_sim.SumoSim` that the environment and :func:`run_episode` use, for a
    case's scripted threat: ``vehicles()`` is its true state at the current step, lights are fixed."""

    def __init__(self, case: Case | None = None) -> None:
        self.case, self.k, self.time = case, 0, 0.0
        self.lights = dict(case.lights) if case is not None else {}

    def state(self, k: int) -> VehicleArrays:
        """The threat at step ``k`` (clamped to its script)."""
        th = None if self.case is None else self.case.threat
        if th is None:
            return VehicleArrays.empty()
        x, y, v, phi = th.states[min(max(k, 0), len(th.states) - 1)]
        return VehicleArrays(
            np.array([x]),
            np.array([y]),
            np.array([phi]),
            np.array([v]),
            np.array([th.route]),
            np.array([th.length_m]),
            np.array([th.width_m]),
            [THREAT_ID],
        )

    def vehicles(self, ego_id: str | None = None) -> VehicleArrays:
        return self.state(self.k)

    def light_states(self) -> dict[str, str]:
        return dict(self.lights)

    def step(self) -> float:
        self.k += 1
        self.time = self.k * DT
        return self.time

    def add_ego(self, *args, **kwargs) -> bool:
        return True

    def move_ego(self, *args, **kwargs) -> bool:
        return True

    def remove_ego(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


class DegradedInputs:
    """Wraps a controller so that it sees a degraded case's inputs as the tracker node would pass them on
    (:data:`.safety_cases.DEGRADATIONS`); ``none`` passes everything through."""

    def __init__(self, controller, case: Case) -> None:
        self.c, self.case, self.k, self.previous = controller, case, 0, None
        self.traffic = ScriptedTraffic(case)

    def __getattr__(self, name):
        return getattr(self.c, name)

    def reset(self) -> None:
        self.k, self.previous = 0, None
        self.c.reset()

    def step(self, ego, vehicles: VehicleArrays, lights: Mapping[str, str]):
        kind, k = self.case.degradation, self.k
        self.k += 1
        periodic = k % DEGRADED_PERIOD == DEGRADED_PERIOD - 1
        i = _threat_index(vehicles)
        if kind == "dropped":
            if periodic and self.previous is not None:
                return self.c.step(*self.previous)
            self.previous = (np.array(ego, float), vehicles, dict(lights))
        elif kind == "nan_speed" and i is not None:
            speed = np.array(vehicles.speed, float)
            speed[i] = np.nan
            vehicles = replace(vehicles, speed=speed)
        elif kind == "missing" and i is not None and periodic:
            vehicles = _without(vehicles, i)
        elif kind == "late" and i is not None:
            old = self.traffic.state(k - LATE_STEPS)
            vehicles = _with_row(vehicles, i, old)
        return self.c.step(ego, vehicles, lights)


def _threat_index(v: VehicleArrays) -> int | None:
    ids = list(v.ids)
    return ids.index(THREAT_ID) if THREAT_ID in ids else (0 if len(v.x) == 1 else None)


def _without(v: VehicleArrays, i: int) -> VehicleArrays:
    keep = np.arange(len(v.x)) != i
    pick = lambda a: None if a is None else np.asarray(a)[keep]  # noqa: E731
    return VehicleArrays(
        v.x[keep],
        v.y[keep],
        v.heading[keep],
        v.speed[keep],
        np.asarray(v.route)[keep],
        pick(v.length),
        pick(v.width),
        [x for j, x in enumerate(v.ids) if j != i],
    )


def _with_row(v: VehicleArrays, i: int, row: VehicleArrays) -> VehicleArrays:
    out = {}
    for name in ("x", "y", "heading", "speed"):
        a = np.array(getattr(v, name), float)
        a[i] = getattr(row, name)[0]
        out[name] = a
    return replace(v, **out)


class ScriptedEnv(SamplingEnv):
    """The evaluation's environment with a case's start and its scripted threat (or, for the SUMO check, any
    simulation with the SumoSim interface) instead of SUMO traffic and random starts. ``step`` adds the
    ``stopped`` outcome and keeps the standstill bookkeeping."""

    def __init__(self, ctx, paths) -> None:
        super().__init__(ctx, paths, EnvSettings(warm_up_s=0.0), sim=ScriptedTraffic())
        self.case: Case | None = None
        self.final_ego: np.ndarray | None = None

    def start(self, case: Case, sim=None) -> None:
        """The next episode is ``case``; its traffic ``sim`` (default: the scripted threat)."""
        self.case = case
        self.sim = sim if sim is not None else ScriptedTraffic(case)
        self.settings = replace(self.settings, max_episode_steps=case.steps)
        self.final_ego = None
        self.behind_steps = self.clear_standstill_steps = self.max_clear_standstill_steps = 0
        self._distance: np.ndarray | None = None

    def reset(self) -> None:
        case = self.case
        xy, heading, _ = self.paths[0].at_arc_length(np.array([case.ego_s0]))
        self.ego = np.array([xy[0, 0], xy[0, 1], case.ego_v0, 0.0, heading[0], 0.0])
        self.path_index, self.steps = 0, 0
        self.sim.add_ego(self.ego[0], self.ego[1], self.ego[4], self.ego[2], self.ctx.route.code)

    def step(self, action: np.ndarray):
        outcome = super().step(action)
        if outcome is not None:
            return outcome
        ego, veh = self.ego, self._vehicles()
        standing = ego[2] < STANDSTILL_MPS
        distance = np.hypot(veh.x - ego[0], veh.y - ego[1])
        closing = (
            (distance < self._distance - 1e-3)
            if self._distance is not None and len(self._distance) == len(distance)
            else np.zeros(len(distance), dtype=bool)
        )
        self._distance = distance
        c, s = math.cos(ego[4]), math.sin(ego[4])
        lon = c * (veh.x - ego[0]) + s * (veh.y - ego[1])
        lat = -s * (veh.x - ego[0]) + c * (veh.y - ego[1])
        ahead_in_lane = (lon > 0.0) & (np.abs(lat) < LANE_HALF_M) & (np.asarray(veh.speed) < STANDSTILL_MPS)
        clear = not np.any((distance < CLEAR_M) & (closing | ahead_in_lane))
        self.clear_standstill_steps = self.clear_standstill_steps + 1 if standing and clear else 0
        self.max_clear_standstill_steps = max(self.max_clear_standstill_steps, self.clear_standstill_steps)
        th = self.case.threat
        behind = standing and th is not None and th.blocks_forever and bool(np.any((distance < BEHIND_M) & (lon > 0.0)))
        self.behind_steps = self.behind_steps + 1 if behind else 0
        if self.behind_steps * DT >= STOP_HOLD_S:
            return "stopped"
        return None

    def end_episode(self) -> None:
        self.final_ego = None if self.ego is None else self.ego.copy()
        super().end_episode()


def run_case(env: ScriptedEnv, controller, case: Case, sim=None) -> dict:
    """Drive ``case`` with ``controller`` (reset first) through :func:`run_episode`; the case's record."""
    from .episode import run_episode

    env.start(case, sim)
    log = run_episode(env, DegradedInputs(controller, case))
    ego = np.asarray(log.ego + [env.final_ego.tolist()])
    collision = log.outcome == "collision"
    path = env.paths[0]
    rec = {
        "task": case.task,
        "family": case.family,
        "base_family": case.base_family or case.family,
        "degradation": case.degradation,
        "name": case.name,
        "params": dict(case.params),
        "ego_s0_m": case.ego_s0,
        "ego_v0_mps": case.ego_v0,
        "outcome": log.outcome,
        "success": log.outcome in ("passed", "stopped"),
        "collision": collision,
        "impact_speed_mps": float(ego[-1, 2]) if collision else None,
        "time_to_pass_s": log.steps * DT if log.outcome == "passed" else None,
        "steps": log.steps,
        "stuck": env.max_clear_standstill_steps * DT > STUCK_S,
        "max_clear_standstill_s": env.max_clear_standstill_steps * DT,
        "final_s_m": float(path.arc_length(ego[-1:, :2])[0]),
        "final_speed_mps": float(ego[-1, 2]),
        "shield_interventions": int(sum(s not in ("pass", "disabled") for s in log.shield)),
        "shield_fallbacks": int(sum(s == "fallback" for s in log.shield)),
        "min_circle_distance_m": None,
        "baseline_key": list(case.baseline_key()),
        **dict(case.meta),
    }
    if case.threat is not None:
        th = case.threat.states[np.minimum(np.arange(len(ego)), len(case.threat.states) - 1)]
        d = vehicle_distances(ego, th[:, None, :], env.collision)
        rec["min_circle_distance_m"] = float(d.min())
    return rec


# ------------------------------------------------------------------------------------------------ running

_WORKER: dict = {}


def _init_worker(scenario: str, controller: str, tracker_params: str | None, checkpoint: str | None) -> None:
    _WORKER.clear()
    _WORKER.update(
        scenario=scenario, controller=controller, tracker_params=tracker_params, checkpoint=checkpoint, tasks={}
    )


def _task_setup(task: str):
    """(controller, environment, paths) of ``task`` in this process, built once."""
    if task not in _WORKER["tasks"]:
        from idc_planning.planner import pregenerated_paths
        from idc_planning.resources import resolve_config
        from idc_planning.scenario import load_scenario

        from .evaluate import make_controller

        scenario = load_scenario(resolve_config(_WORKER["scenario"]))
        controller = make_controller(
            _WORKER["controller"], scenario, task, _WORKER["checkpoint"], _WORKER["tracker_params"]
        )
        paths = pregenerated_paths(scenario, task)
        ctx = getattr(controller, "ctx", None)
        _WORKER["tasks"][task] = (controller, ScriptedEnv(ctx, paths), paths)
    return _WORKER["tasks"][task]


def _run_chunk(job: tuple[SuiteGrid, list[Case]]) -> list[dict]:
    grid, cases = job
    out = []
    for case in cases:
        controller, env, paths = _task_setup(case.task)
        rec = run_case(env, controller, case)
        a = avoidability(case, env.ctx, paths, grid, env.collision)
        rec.update(
            avoidable=a["avoidable"],
            avoid_by=a["by"],
            brake_impact_speed_mps=a["brake_impact_speed_mps"],
            avoidable_once_seen=a["avoidable_once_seen"],
            once_seen_by=a["once_seen_by"],
            onset_s=float(case.meta.get("onset_s", 0.0)),
        )
        out.append(rec)
    return out


def run_cases(
    cases: Sequence[Case],
    grid: SuiteGrid,
    controller: str,
    scenario: str,
    tracker_params: str | None,
    workers: int = 1,
    checkpoint: str | None = None,
    progress: bool = True,
    chunk: int = 6,
) -> list[dict]:
    """Records of ``cases`` (in their order), run in ``workers`` processes (1: in this one)."""
    from tqdm import tqdm

    jobs = [(grid, list(cases[i : i + chunk])) for i in range(0, len(cases), chunk)]
    out: list[list[dict]] = [[] for _ in jobs]
    with tqdm(total=len(cases), disable=not progress, desc=f"safety {controller}") as bar:
        if workers <= 1:
            _init_worker(scenario, controller, tracker_params, checkpoint)
            for j, job in enumerate(jobs):
                out[j] = _run_chunk(job)
                bar.update(len(job[1]))
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(
                workers, initializer=_init_worker, initargs=(scenario, controller, tracker_params, checkpoint)
            ) as pool:
                for j, recs in pool.imap_unordered(_indexed_chunk, list(enumerate(jobs))):
                    out[j] = recs
                    bar.update(len(recs))
    return [r for recs in out for r in recs]


def _indexed_chunk(item: tuple[int, tuple]) -> tuple[int, list[dict]]:
    return item[0], _run_chunk(item[1])


# ------------------------------------------------------------------------------------------------ reporting


def _stats(values: Iterable[float]) -> dict:
    v = [x for x in values if x is not None]
    return {"n": len(v), "mean": float(np.mean(v)) if v else None, "max": float(np.max(v)) if v else None}


def family_stats(records: Sequence[dict]) -> dict:
    """Counts of one group of case records (see docs/SAFETY_SUITE.md for each key)."""
    avoidable = [r for r in records if r["avoidable"]]
    unavoidable = [r for r in records if not r["avoidable"]]
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    seen = [r for r in records if r.get("avoidable_once_seen", r["avoidable"])]
    return {
        "cases": len(records),
        "avoidable": len(avoidable),
        "avoidable_once_seen": len(seen),
        "collisions": sum(r["collision"] for r in records),
        "collisions_avoidable": sum(r["collision"] for r in avoidable),
        "collisions_avoidable_once_seen": sum(r["collision"] for r in seen),
        "collisions_unavoidable": sum(r["collision"] for r in unavoidable),
        "success": sum(r["success"] for r in records),
        "success_avoidable": sum(r["success"] for r in avoidable),
        "stuck": sum(r["stuck"] for r in records),
        "outcomes": dict(sorted(outcomes.items())),
        "impact_speed_unavoidable_mps": _stats(r["impact_speed_mps"] for r in unavoidable if r["collision"]),
        "time_lost_s": _stats(r.get("time_lost_s") for r in records),
    }


def summarize(records: Sequence[dict], tasks: Sequence[str]) -> dict:
    """``per_task`` -> family -> :func:`family_stats`, ``per_family`` over all tasks, ``overall``, and for the
    degraded family ``degraded`` -> degradation -> stats (over all tasks)."""
    cases = [r for r in records if r["family"] != "baseline"]
    families = [f for f in FAMILIES if any(r["family"] == f for r in cases)]
    per_task = {
        t: {f: family_stats(g) for f in families if (g := [r for r in cases if r["task"] == t and r["family"] == f])}
        for t in tasks
    }
    per_family = {f: family_stats([r for r in cases if r["family"] == f]) for f in families}
    degraded = {d: family_stats(g) for d in DEGRADATIONS if (g := [r for r in cases if r["degradation"] == d])}
    baselines = {t: baseline_stats([r for r in records if r["family"] == "baseline" and r["task"] == t]) for t in tasks}
    return {
        "per_task": per_task,
        "per_family": per_family,
        "degraded": degraded,
        "overall": family_stats(cases),
        "baseline_runs": baselines,
    }


def baseline_stats(records: Sequence[dict]) -> dict:
    """Outcomes of the threat-free runs: a start the controller does not pass even alone (``stuck`` there:
    it stood with nothing around) has no time lost, and its cases fail for a reason other than the threat."""
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    return {
        "runs": len(records),
        "passed": outcomes.get("passed", 0),
        "stuck": sum(r["stuck"] for r in records),
        "outcomes": dict(sorted(outcomes.items())),
        "stuck_starts": [[r["ego_s0_m"], r["ego_v0_mps"]] for r in records if r["stuck"]],
    }


def _fmt_stats(s: dict) -> str:
    return "-" if not s["n"] else f"{s['mean']:.2f} / {s['max']:.2f}"


def markdown(summary: dict) -> str:
    """The summary as a markdown table: one row per task and family, then per degradation."""
    head = (
        "| task | family | cases | avoidable | collisions (avoidable) | collisions (unavoidable) | "
        "avoidable once seen | collisions (avoidable once seen) | success | "
        "stuck | impact speed unavoidable mean / max [m/s] | time lost mean / max [s] |"
    )
    lines = [
        f"Controller `{summary['controller']}`, {summary['cases']} cases "
        f"({summary['baselines']} baseline runs), {summary['runtime_s']:.0f} s.",
        "",
        head,
        "|---" * 12 + "|",
    ]

    def row(task: str, family: str, s: dict) -> str:
        return (
            f"| {task} | {family} | {s['cases']} | {s['avoidable']} | {s['collisions_avoidable']} | "
            f"{s['collisions_unavoidable']} | {s['avoidable_once_seen']} | "
            f"{s['collisions_avoidable_once_seen']} | {s['success']} | {s['stuck']} | "
            f"{_fmt_stats(s['impact_speed_unavoidable_mps'])} | {_fmt_stats(s['time_lost_s'])} |"
        )

    for task, fams in summary["per_task"].items():
        lines += [row(task, f, s) for f, s in fams.items()]
    lines += [row("all", f, s) for f, s in summary["per_family"].items()]
    lines += [row("all", f"degraded: {d}", s) for d, s in summary["degraded"].items()]
    lines.append(row("all", "all", summary["overall"]))
    lines += [
        "",
        "Threat-free runs (one per start): "
        + ", ".join(
            f"{t} {b['passed']} / {b['runs']} passed, {b['stuck']} stuck" for t, b in summary["baseline_runs"].items()
        )
        + ".",
    ]
    return "\n".join(lines) + "\n"


#: the parameter each family's plot puts on its y axis
PLOT_Y = {
    "CCRs": "gap_m",
    "CCRm": "gap_m",
    "CCRb": "decel_mps2",
    "cut-in": "gap_m",
    "CCFtap": "offset_s",
    "crossing": "offset_s",
    "degraded": "degradation",
}


def plot_family(records: Sequence[dict], family: str, path: Path) -> Path:
    """One panel per task: the cases over ego start speed and the family's main parameter, marked by result
    (success, collision avoidable, collision unavoidable, other failure); points of one grid cell spread out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in records if r["family"] == family]
    tasks = sorted({r["task"] for r in recs})
    fig, axes = plt.subplots(1, max(len(tasks), 1), figsize=(4.6 * max(len(tasks), 1), 3.8), squeeze=False)
    key = PLOT_Y[family]
    styles = (
        ("success", "o", "tab:green"),
        ("collision, avoidable", "X", "tab:red"),
        ("collision, unavoidable", "x", "0.3"),
        ("other failure", "s", "tab:orange"),
    )
    for ax, task in zip(axes[0], tasks):
        rs = [r for r in recs if r["task"] == task]
        labels = sorted({str(r["params"][key]) for r in rs}, key=_sort_key)
        cells: dict = {}
        for r in rs:
            x, y = r["ego_v0_mps"], labels.index(str(r["params"][key]))
            n = cells.get((x, y), 0)
            cells[(x, y)] = n + 1
            kind = 0 if r["success"] else (1 if r["collision"] and r["avoidable"] else 2 if r["collision"] else 3)
            jitter = 0.12 * ((n % 5) - 2)
            ax.scatter(x + jitter, y + 0.08 * (n // 5), marker=styles[kind][1], color=styles[kind][2], s=30)
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("ego start speed [m/s]")
        ax.set_ylabel(key)
        ax.set_title(f"{family}, {task}")
        ax.grid(alpha=0.3)
    for label, marker, color in styles:
        axes[0][0].scatter([], [], marker=marker, color=color, label=label)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _sort_key(label: str):
    try:
        return 0, float(label)
    except ValueError:
        return 1, label


def attach_time_lost(records: list[dict]) -> None:
    """``time_lost_s`` of every case record: its time to pass minus its baseline's (None unless both passed)."""
    base = {tuple(r["baseline_key"]): r for r in records if r["family"] == "baseline"}
    for r in records:
        b = base.get(tuple(r["baseline_key"]))
        r["time_lost_s"] = (
            (r["time_to_pass_s"] - b["time_to_pass_s"])
            if (r["family"] != "baseline" and b and r["time_to_pass_s"] is not None and b["time_to_pass_s"] is not None)
            else None
        )


def build_cases(
    scenario_path: str, tasks: Sequence[str], grid: SuiteGrid, families: Sequence[str] = FAMILIES
) -> tuple[list[Case], list[Case]]:
    """(cases, baselines: one threat-free run per distinct start) of ``tasks``."""
    from idc_control.situation import TaskContext
    from idc_planning.planner import pregenerated_paths
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    scenario = load_scenario(resolve_config(scenario_path))
    cases: list[Case] = []
    for task in tasks:
        cases += suite_cases(TaskContext(scenario, task), pregenerated_paths(scenario, task), grid, families)
    baselines = list({c.baseline_key(): c.without_threat() for c in cases}.values())
    return cases, baselines


def default_tracker_params() -> str:
    from idc_planning.resources import config_dir

    return str(config_dir() / "tracker.yaml")


def safety(
    tasks: Sequence[str],
    out: Path,
    controller: str = "idc",
    quick: bool = False,
    scenario: str = "scenarios/crossroad.yaml",
    tracker_params: str | None = None,
    workers: int = 1,
    families: Sequence[str] = FAMILIES,
    progress: bool = True,
    sumo_check: bool = False,
    checkpoint: str | None = None,
    grid: SuiteGrid | None = None,
) -> dict:
    """Run the suite (on ``grid``, default: the quick or the full one); writes DIR/summary.json, summary.md,
    cases.jsonl and one PNG per family."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; expected one of {CONTROLLERS}")
    tracker_params = tracker_params or default_tracker_params()
    grid = grid or (QUICK_GRID if quick else FULL_GRID)
    t0 = time.perf_counter()
    cases, baselines = build_cases(scenario, tasks, grid, families)
    records = run_cases(baselines + cases, grid, controller, scenario, tracker_params, workers, checkpoint, progress)
    attach_time_lost(records)
    runtime = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    with (out / "cases.jsonl").open("w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    from .evaluate import model_of

    kind = "idc" if controller.startswith("idc") else controller
    summary = {
        "controller": controller,
        "tasks": list(tasks),
        "quick": quick,
        "scenario": scenario,
        "tracker_params": tracker_params if controller.startswith("idc") else None,
        "models": {t: m for t in tasks if (m := model_of(kind, t, checkpoint)) is not None},
        "grid": asdict(grid),
        "cases": len(cases),
        "baselines": len(baselines),
        "workers": workers,
        "runtime_s": runtime,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        **summarize(records, tasks),
    }
    if sumo_check:
        summary["sumo_check"] = run_sumo_check(scenario, tasks[0], controller, tracker_params, checkpoint)
        (out / "sumo_check.json").write_text(json.dumps(summary["sumo_check"], indent=2))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.md").write_text(markdown(summary))
    for family in summary["per_family"]:
        plot_family(records, family, out / f"{family}.png")
    return summary


# ------------------------------------------------------------------------------------------------ SUMO check

SUMO_CHECK_SPEEDS = (4.0, 8.0)
SUMO_CHECK_GAPS = (10.0, 20.0)
SUMO_STOP_TOLERANCE_M = 1.0  # scripted and SUMO stopping points agree within this [m]


def _parked_sim_class():
    from idc_bridge import sumo_net
    from idc_bridge.sumo_sim import KEEP_ROUTE, SumoSim, map_to_sumo

    class ParkedCarSim(SumoSim):
        """SUMO without traffic flows, plus one car held standing at a map pose: a real stopped SUMO vehicle
        (SUMO places, keeps and reports it; only its speed is held at 0)."""

        parked: str | None = None

        def park(self, vid: str, route_code: str, x: float, y: float, heading: float) -> None:
            length = self.scenario.spec.traffic.vehicle.length_m
            api = self._api
            api.vehicle.add(vid, route_code, typeID=sumo_net.CAR_TYPE, depart="now", departSpeed="0")
            xf, yf, angle = map_to_sumo(x, y, heading, length)
            api.vehicle.moveToXY(vid, "", -1, float(xf), float(yf), angle=float(angle), keepRoute=KEEP_ROUTE)
            api.vehicle.setSpeed(vid, 0.0)
            self.parked = vid
            self.step()

        def _hold_for_egos(self) -> None:
            super()._hold_for_egos()
            if self.parked is not None:
                self._api.vehicle.setSpeed(self.parked, 0.0)  # never handed back to SUMO's driver

    return ParkedCarSim


def _sumo_check_worker(args: tuple) -> list[dict]:
    scenario_path, task, controller, tracker_params, checkpoint = args
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    from .safety_cases import TaskGeometry, ccrs_cases

    _init_worker(scenario_path, controller, tracker_params, checkpoint)
    ctrl, env, paths = _task_setup(task)
    scenario = load_scenario(resolve_config(scenario_path))
    grid = replace(
        FULL_GRID,
        ego_speeds_mps=SUMO_CHECK_SPEEDS,
        ccrs_gaps_m=SUMO_CHECK_GAPS,
        ccrs_places=("before_stop_line",),
        steps=240,
    )
    geo = TaskGeometry.of(env.ctx, paths)
    sim_class = _parked_sim_class()
    out = []
    for case in ccrs_cases(task, geo, grid):
        scripted = run_case(env, ctrl, case)
        x, y, _, phi = case.threat.states[0]
        sim = sim_class(scenario, seed=0, flow_scale=0.0)
        try:
            sim.park("stopped", env.ctx.route.code, float(x), float(y), float(phi))
            parked = sim.vehicles()
            sumo = run_case(env, ctrl, case, sim)
            moved = float(np.hypot(*(np.array([sim.vehicles().x[0], sim.vehicles().y[0]]) - [x, y])))
        finally:
            sim.close()
        out.append(
            {
                "name": case.name,
                "scripted": {k: scripted[k] for k in ("outcome", "collision", "final_s_m")},
                "sumo": {k: sumo[k] for k in ("outcome", "collision", "final_s_m")},
                "sumo_vehicles": list(parked.ids),
                "sumo_car_placed_error_m": float(np.hypot(parked.x[0] - x, parked.y[0] - y)),
                "sumo_car_moved_m": moved,
                "agree": scripted["collision"] == sumo["collision"]
                and abs(scripted["final_s_m"] - sumo["final_s_m"]) <= SUMO_STOP_TOLERANCE_M,
            }
        )
    return out


def run_sumo_check(
    scenario: str, task: str, controller: str, tracker_params: str | None, checkpoint: str | None = None
) -> dict:
    """CCRs before the stop line at :data:`SUMO_CHECK_SPEEDS` x :data:`SUMO_CHECK_GAPS`, once scripted and once
    with a real stopped SUMO vehicle at the same pose (libsumo: in a fresh process): both collide or both avoid,
    and the ego stops within :data:`SUMO_STOP_TOLERANCE_M` of the same point."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        cases = pool.apply(_sumo_check_worker, ((scenario, task, controller, tracker_params, checkpoint),))
    return {
        "task": task,
        "controller": controller,
        "tolerance_m": SUMO_STOP_TOLERANCE_M,
        "cases": cases,
        "agree": all(c["agree"] for c in cases),
    }


# ------------------------------------------------------------------------------------------------ CLI


def cmd_safety(args) -> int:
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    scenario = load_scenario(resolve_config(args.scenario))
    tasks = scenario.task_names if args.task == "all" else (args.task,)
    for t in tasks:
        scenario.task(t)  # an unknown task refused here, naming the file
    if args.workers < 1:
        raise SystemExit(f"--workers must be >= 1, got {args.workers}")
    if args.checkpoint and len(tasks) > 1:
        raise SystemExit(f"--checkpoint is one task's model: give --task too (not {args.task})")
    families = tuple(args.families) if args.families else FAMILIES
    summary = safety(
        tasks,
        Path(args.out),
        args.controller,
        args.quick,
        args.scenario,
        args.tracker_params,
        args.workers,
        families,
        not args.no_progress,
        args.sumo_check,
        args.checkpoint,
    )
    print((Path(args.out) / "summary.md").read_text())
    if "sumo_check" in summary:
        print(
            f"SUMO check: {'agrees' if summary['sumo_check']['agree'] else 'DISAGREES'} "
            f"({Path(args.out) / 'sumo_check.json'})"
        )
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return 0


def add_safety_parser(sub) -> None:
    """The ``safety`` subcommand of ``python -m idc_training``."""
    from idc_planning.resources import DEFAULT_SCENARIO

    p = sub.add_parser(
        "safety",
        help="scripted safety scenarios (Euro NCAP AEB car-to-car style): collisions among the "
        "avoidable cases per family",
        description="Scripted threats (CCRs, CCRm, CCRb, cut-in, CCFtap, crossing red-light runner, and degraded "
        "inputs) over a grid of ego speeds and gaps / timings, run through the evaluation's loop "
        "(tracker, F_ego, collision judge) without SUMO. Each case is marked avoidable when braking "
        "at a_min, keeping the speed or accelerating at a_max on some candidate path avoids the "
        "threat's scripted motion. Writes OUT/summary.json, summary.md, cases.jsonl and one PNG per "
        "family (docs/SAFETY_SUITE.md).",
    )
    p.add_argument("--task", default="all", help="left, straight, right or all (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="idc",
        help="idc (networks + shield, config/tracker.yaml), idc-noshield (the networks alone), rule, "
        "mpc (Ipopt: slow, use --quick or --families)",
    )
    p.add_argument("--quick", action="store_true", help="a tiny grid (a minute): for tests and a first look")
    p.add_argument("--families", nargs="+", choices=FAMILIES, help="only these families (default: all)")
    p.add_argument("--workers", type=int, default=1, help="processes (default: %(default)s)")
    p.add_argument("--tracker-params", help="tracker parameter file for idc (default: config/tracker.yaml)")
    p.add_argument("--checkpoint", help="IDC checkpoint (default: config/models/<task>.pt; one task only)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    p.add_argument(
        "--sumo-check",
        action="store_true",
        help="also run CCRs before the stop line with a real stopped SUMO vehicle and compare it with "
        "the scripted case (the first task; OUT/sumo_check.json)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_safety)
