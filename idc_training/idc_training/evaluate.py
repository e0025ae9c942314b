"""Closed-loop evaluation in SUMO: episodes per task and controller, metrics of the paper's Table IV.

``python -m idc_training evaluate --task left --controller idc --episodes 100 --workers 2 --out DIR``

Each worker process owns one SUMO (libsumo is one per process) and runs whole episodes with the same
core code as the nodes (:func:`episode.run_episode`). Episodes are paired: episode ``k`` of a task starts
fresh traffic seeded by (``--seed``, task, ``k``) alone (:func:`episode_seed`), warmed up 60 s plus a uniform
part of a signal cycle, so every controller, checkpoint and ``--workers`` count meets the same traffic and
start state in it (were a worker's episodes to share one SUMO, the queue an episode met would depend on how
the controller had driven the ones before). Metrics per task and overall:

* ``success_rate`` (passed the junction), ``collisions``, ``red_light_violations``,
  ``failures`` (a decision took longer than 1 s, the paper's failure definition),
* ``time_to_pass_mean_s`` / ``_std_s`` over passed episodes: from the episode's start to 10 m past the exit line,
  waiting at red included,
* ``junction_time_mean_s`` / ``_std_s`` over passed episodes: the time the ego's centre spent inside the junction
  box, the paper's "time used to pass the intersection" (its 7.86 +- 3.52 s over 100 runs cannot include waiting
  at red: the signal cycle is 60 s, with 35 s of red for each approach),
* ``comfort_index`` = 1.4 sqrt(mean(a_x^2) + mean(a_y^2)) over all steps (the paper's), of the accelerations
  the car body has (:func:`idc_bridge.episode_log.body_accelerations`: a brake held at standstill counts 0, not
  the commanded -3 m/s^2); ``comfort_index_commanded`` is the index of the commanded acceleration, for comparison,
* ``compute_ms_p50``, ``compute_ms_upper_quantile`` (the 75 % quantile: the paper's box-plot upper
  quartile), ``compute_ms_std``, ``compute_ms_max``, ``shield_rate`` (cycles the shield changed the action),
* ``clairvoyant_mean_s`` and ``time_to_pass_over_bound_mean`` / ``_max``: each episode's clairvoyant bound
  (:mod:`.clairvoyant`: the earliest lawful pass through the episode's traffic replayed without the ego, the same
  for every controller) and the passed episodes' time to pass over it.

``--resume`` adds episodes to an output folder (the evaluation's settings must be the folder's): each finished
episode is appended to ``episodes.jsonl`` at once, so a run cut off keeps what it had; records without a bound
get one. ``--render K`` drives episode K again and draws it (:func:`render`).

``--noise-level L`` (0..6) adds the paper's Table V Gaussian noise to what the controller observes: the
ego position (std as delta_p) and heading (std as delta_phi), and the other vehicles' position, speed
and heading.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from queue import Empty
from typing import Mapping, Sequence

import numpy as np

from idc_bridge.episode_log import body_accelerations, comfort_index

# Table V: std per noise level 0..6.
NOISE_P = (0.0, 0.017, 0.033, 0.051, 0.068, 0.085, 0.102)  # delta_p [m]
NOISE_PHI_DEG = NOISE_P  # delta_phi [deg], same numbers
NOISE_OTHER_XYV = tuple(0.05 * i for i in range(7))  # other vehicles p_x, p_y [m], v_lon [m/s]
NOISE_OTHER_PHI_DEG = tuple(1.4 * i for i in range(7))  # [deg]
# Episode limit [steps of 0.1 s]: two signal cycles. An ego that starts at red waits up to 35 s for green, and the
# permissive left turn at 800 veh/h per lane then finds its gap only at the end of green (sumo_cli --yield-gaps).
EPISODE_STEPS = 1200
#: Traffic warm-up before each episode [s], plus a uniform part of one signal cycle (the start phase).
EPISODE_WARM_UP_S = 60.0


@dataclass(frozen=True)
class EvalJob:
    scenario: str
    task: str
    controller: str
    checkpoint: str | None
    episodes: list
    seed: int  # the evaluation's --seed; each episode's own: episode_seed
    flow_scale: float
    noise_level: int
    max_steps: int
    tracker_params: str | None = None
    warm_up_s: float = EPISODE_WARM_UP_S
    bound: bool = True  # also each episode's clairvoyant bound
    bound_only: tuple = ()  # episodes of earlier records that only need their bound


class NoisyInputs:
    """Wraps a controller so it sees its inputs with Table V noise."""

    def __init__(self, controller, level: int, seed: int) -> None:
        self.c, self.level, self.rng = controller, level, np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        """Restart the noise sequence (per episode, so that a paired episode gets the same noise)."""
        self.rng = np.random.default_rng(seed)

    def __getattr__(self, name):
        return getattr(self.c, name)

    def step(self, ego, vehicles, lights):
        if self.level == 0:
            return self.c.step(ego, vehicles, lights)
        from idc_control.situation import VehicleArrays

        L, r = self.level, self.rng
        e = np.array(ego, float)
        e[:2] += r.normal(0.0, NOISE_P[L], 2)
        e[4] += math.radians(r.normal(0.0, NOISE_PHI_DEG[L]))
        n = len(vehicles.x)
        v = VehicleArrays(
            vehicles.x + r.normal(0, NOISE_OTHER_XYV[L], n),
            vehicles.y + r.normal(0, NOISE_OTHER_XYV[L], n),
            vehicles.heading + np.radians(r.normal(0, NOISE_OTHER_PHI_DEG[L], n)),
            vehicles.speed + r.normal(0, NOISE_OTHER_XYV[L], n),
            vehicles.route,
            vehicles.length,
            vehicles.width,
            vehicles.ids,
        )
        return self.c.step(e, v, lights)


def controller_checkpoint(kind: str, task: str, checkpoint: str | None) -> str | None:
    """The checkpoint the controller ``kind`` runs for ``task``: ``checkpoint``, else the shipped model (IDC:
    ``config/models/<task>.pt``, SAC: ``sac_<task>.pt``); None for the MPC and rule baselines, which have none."""
    from idc_control.checkpoint import shipped_model

    if kind in ("idc", "idc-noshield", "sac"):
        return checkpoint or str(shipped_model(task, "sac" if kind == "sac" else "idc"))
    return None


def model_of(kind: str, task: str, checkpoint: str | None) -> dict | None:
    """Which model an evaluation drove: checkpoint path, training iteration and wall time [s] (None where the
    checkpoint does not record them); None for a controller without a checkpoint."""
    from idc_control.checkpoint import read_meta

    path = controller_checkpoint(kind, task, checkpoint)
    if path is None:
        return None
    meta = read_meta(path)
    return {"checkpoint": path, "iteration": meta.get("iteration"), "wall_time_s": meta.get("wall_time_s")}


def make_controller(kind: str, scenario, task: str, checkpoint: str | None, tracker_params: str | None = None):
    """The controller of ``kind``; IDC with the settings of ``tracker_params`` (a tracker parameter file such
    as config/tracker.yaml; default: the TrackerSettings defaults); ``idc-noshield`` is the networks alone:
    shield and lateral acceleration governor off."""
    from dataclasses import replace

    from idc_control.lateral_governor import GovernorSettings
    from idc_control.tracker import load_tracker, load_tracker_settings

    ckpt = controller_checkpoint(kind, task, checkpoint)
    if kind in ("idc", "idc-noshield"):
        settings = load_tracker_settings(tracker_params)
        if kind == "idc-noshield":
            settings = replace(settings, shield_enabled=False, governor=GovernorSettings(lateral_accel_mps2=0.0))
        return load_tracker(ckpt, scenario, task, settings)
    if kind == "mpc":
        from .baselines import MPCTracker

        return MPCTracker(scenario, task)
    if kind == "rule":
        from .rule_based import RuleBasedController

        return RuleBasedController(scenario, task)
    if kind == "sac":
        from .sac import SACController

        return SACController(ckpt, scenario, task)
    raise ValueError(f"unknown controller {kind!r}; expected idc, idc-noshield, mpc, rule or sac")


def junction_time_s(scenario, ego: np.ndarray, dt: float = 0.1) -> float:
    """Time [s] the ego's centre spent inside the junction box over the ego states ``ego`` (N, 6), one per ``dt``."""
    return float(np.count_nonzero(scenario.in_junction(np.asarray(ego)[:, :2])) * dt)


_PROGRESS = None  # a worker process's queue for per-episode outcomes (set by the pool's initializer)


def episode_seed(seed: int, task_index: int, episode: int) -> int:
    """SUMO, start-state and noise seed of episode ``episode`` of the scenario's task number ``task_index`` in an
    evaluation seeded ``seed``: a function of these three alone (a non-negative 31-bit int), so the episode is
    the same for every controller and any worker split."""
    if min(seed, task_index, episode) < 0:
        raise ValueError(
            f"episode_seed needs non-negative seed, task index and episode, got {seed}, {task_index}, {episode}"
        )
    return int(np.random.SeedSequence([seed, task_index, episode]).generate_state(1)[0] >> 1)


def _init_worker(queue) -> None:
    global _PROGRESS
    _PROGRESS = queue


class _Episodes:
    """One worker's SUMO, controller and paths for ``job``'s episodes."""

    def __init__(self, job: EvalJob) -> None:
        from idc_control.situation import TaskContext
        from idc_planning.planner import pregenerated_paths
        from idc_planning.resources import resolve_config
        from idc_planning.scenario import load_scenario

        from .config import EnvSettings
        from .env import SamplingEnv

        self.job = job
        self.scenario = load_scenario(resolve_config(job.scenario))
        self.controller = NoisyInputs(
            make_controller(job.controller, self.scenario, job.task, job.checkpoint, job.tracker_params),
            job.noise_level,
            job.seed,
        )
        self.paths = pregenerated_paths(self.scenario, job.task)
        self.env = SamplingEnv(
            self.controller.ctx,
            self.paths,
            EnvSettings(warm_up_s=0.0, flow_scale=job.flow_scale, max_episode_steps=job.max_steps),
            seed=job.seed,
        )
        self.bound_ctx = TaskContext(self.scenario, job.task)  # the bound is the same for every controller
        self.task_index = self.scenario.task_names.index(job.task)

    def seed(self, ep: int) -> int:
        return episode_seed(self.job.seed, self.task_index, ep)

    def run(self, ep: int, record_vehicles: bool = False):
        """Episode ``ep``: its record and its log."""
        from .episode import run_episode

        job, env = self.job, self.env
        ep_seed = self.seed(ep)
        env.restart_traffic(ep_seed, job.warm_up_s, phase_spread_s=self.scenario.cycle_s)
        self.controller.reseed(ep_seed)
        log = run_episode(env, self.controller, record_vehicles)
        rec = log.summary()
        a = np.asarray(log.command)
        raw = np.asarray(log.raw_action)  # the controller's own action, before governor and shield
        ego = np.asarray(log.ego)
        a_x, a_y = body_accelerations(ego, a)
        rec.update(
            {
                "episode": ep,
                "controller": job.controller,
                "noise_level": job.noise_level,
                "compute_ms": log.compute_ms,
                "a_lon": a[:, 1].tolist(),
                "a_x": a_x.tolist(),
                "a_lat": a_y.tolist(),
                "v_lon": ego[:, 2].tolist(),
                "v_lat": ego[:, 3].tolist(),
                "yaw_rate": ego[:, 5].tolist(),
                "steering": a[:, 0].tolist(),
                "raw_steering": raw[:, 0].tolist(),
                "raw_accel": raw[:, 1].tolist(),
                "shield": log.shield,
                "chosen": log.chosen,
                "start": log.ego[0],
                "junction_time_s": junction_time_s(self.scenario, ego) if log.outcome == "passed" else None,
                "collision": env.last_collision if log.outcome == "collision" else None,
            }
        )
        if job.bound:
            rec.update(self.bound(ep, np.asarray(log.ego[0], float)))
        return rec, log

    def bound(self, ep: int, start: np.ndarray | None = None) -> dict:
        """The clairvoyant bound of episode ``ep``: its traffic replayed without the ego (the same seed, warm-up
        and start draw); ``start``: the episode's logged start, which the replay must reproduce."""
        from .clairvoyant import episode_bound, record_traffic

        job, env = self.job, self.env
        env.restart_traffic(self.seed(ep), job.warm_up_s, phase_spread_s=self.scenario.cycle_s)
        env.reset()
        ego0 = env.ego.copy()
        if start is not None and not np.allclose(ego0, start, atol=1e-9):
            env.end_episode()
            raise RuntimeError(
                f"clairvoyant bound of {job.task} episode {ep}: the replay starts at {ego0.tolist()}, "
                f"the episode started at {start.tolist()} (SUMO not deterministic?)"
            )
        return episode_bound(self.bound_ctx, self.paths, ego0, record_traffic(env, job.max_steps))

    def close(self) -> None:
        self.env.close()


def _worker(job: EvalJob) -> list[dict]:
    runner = _Episodes(job)
    out = []
    try:
        for ep in job.episodes:
            rec, _ = runner.run(ep)
            out.append(rec)
            if _PROGRESS is not None:
                _PROGRESS.put(rec)
        for ep in job.bound_only:
            rec = {"task": job.task, "episode": ep, "bound_only": True, **runner.bound(ep)}
            out.append(rec)
            if _PROGRESS is not None:
                _PROGRESS.put(rec)
    finally:
        runner.close()
    return out


def _collision_sides(records: Sequence[dict]) -> dict:
    """Collisions per side of the ego (``front``, ``left in junction``, ...)."""
    return _count_collisions(records, lambda c: f"{c['side']}{' in junction' if c['ego_in_junction'] else ''}")


def _collision_routes(records: Sequence[dict]) -> dict:
    """Collisions per route of the other vehicle (``?``: a route the scenario does not know)."""
    return _count_collisions(records, lambda c: c["other_route"])


def _count_collisions(records: Sequence[dict], key) -> dict:
    counts: dict = {}
    for r in records:
        c = r.get("collision")
        if c:
            k = key(c)
            counts[k] = counts.get(k, 0) + 1
    return dict(sorted(counts.items()))


def aggregate(records: Sequence[dict]) -> dict:
    """Table IV metrics over episode records."""
    n = len(records)
    if n == 0:
        return {"episodes": 0}
    ms = np.concatenate([np.asarray(r["compute_ms"]) for r in records])
    passed = [r["time_to_pass_s"] for r in records if r["passed"]]
    in_box = [r["junction_time_s"] for r in records if r["passed"] and r.get("junction_time_s") is not None]
    a_cmd = np.concatenate([np.asarray(r["a_lon"]) for r in records])
    a_x = np.concatenate([np.asarray(r["a_x"]) for r in records])
    a_lat = np.concatenate([np.asarray(r["a_lat"]) for r in records])
    shield = [s for r in records for s in r["shield"]]
    return {
        "episodes": n,
        "success_rate": sum(r["passed"] for r in records) / n,
        "collisions": sum(r["collisions"] for r in records),
        "red_light_violations": sum(r["red_light_violations"] for r in records),
        "failures": int(sum(np.any(np.asarray(r["compute_ms"]) > 1000.0) for r in records)),
        "outcomes": {k: sum(r["outcome"] == k for r in records) for k in sorted({r["outcome"] for r in records})},
        # where the collisions were: "rear" = another vehicle drove into the ego from behind
        "collision_sides": _collision_sides(records),
        # and with whom: a side alone does not tell an own-route leader from crossing traffic
        "collision_routes": _collision_routes(records),
        "time_to_pass_mean_s": float(np.mean(passed)) if passed else None,
        "time_to_pass_std_s": float(np.std(passed)) if passed else None,
        "junction_time_mean_s": float(np.mean(in_box)) if in_box else None,
        "junction_time_std_s": float(np.std(in_box)) if in_box else None,
        "comfort_index": comfort_index(a_x, a_lat),
        "comfort_index_commanded": comfort_index(a_cmd, a_lat),  # of the commanded acceleration, for comparison
        "compute_ms_p50": float(np.percentile(ms, 50)),
        "compute_ms_upper_quantile": float(np.percentile(ms, 75)),
        "compute_ms_p99": float(np.percentile(ms, 99)),
        "compute_ms_std": float(np.std(ms)),
        "compute_ms_max": float(np.max(ms)),
        "shield_rate": float(np.mean([s not in ("pass", "disabled") for s in shield])) if shield else 0.0,
        "outcomes_by_queue_ahead": outcomes_by_queue_ahead(records),
        **ratio_to_bound(records),
    }


def ratio_to_bound(records: Sequence[Mapping]) -> dict:
    """Over the passed episodes with a bound: mean and max of time to pass / clairvoyant bound, and their count;
    also the mean bound [s] over all episodes that have one."""
    bounds = [r["clairvoyant_s"] for r in records if r.get("clairvoyant_s")]
    ratios = [
        r["time_to_pass_s"] / r["clairvoyant_s"]
        for r in records
        if r.get("passed") and r.get("clairvoyant_s") and r.get("time_to_pass_s") is not None
    ]
    return {
        "clairvoyant_mean_s": float(np.mean(bounds)) if bounds else None,
        "time_to_pass_over_bound_mean": float(np.mean(ratios)) if ratios else None,
        "time_to_pass_over_bound_max": float(np.max(ratios)) if ratios else None,
        "episodes_with_bound": len(ratios),
    }


QUEUE_BINS = ("0", "1", "2", "3+")  # vehicles of the ego's route ahead of it at the start


def outcomes_by_queue_ahead(records: Sequence[dict]) -> dict:
    """Outcome counts per queue ahead of the ego at its start (``queue_ahead`` of the records, binned as
    :data:`QUEUE_BINS`): an unprotected left turn whose SUMO predecessors clear 2-3 a signal cycle cannot pass
    within two cycles behind 3 or more of them, whatever it does. Records without the count are left out."""
    out: dict = {}
    for r in records:
        q = r.get("queue_ahead")
        if q is None:
            continue
        b = QUEUE_BINS[min(int(q), len(QUEUE_BINS) - 1)]
        out.setdefault(b, {})
        out[b][r["outcome"]] = out[b].get(r["outcome"], 0) + 1
    return {b: dict(sorted(out[b].items())) for b in QUEUE_BINS if b in out}


def format_queue_outcomes(by_queue: dict) -> str:
    """:func:`outcomes_by_queue_ahead` as one cell: ``"0: 24/24, 1: 10/10, ..."`` (passed / episodes per bin)."""
    return ", ".join(f"{b}: {c.get('passed', 0)}/{sum(c.values())}" for b, c in by_queue.items())


# Table IV rows: label, aggregate() key, format (a format string, or a function of the value).
TABLE_ROWS = (
    ("compute time upper quantile [ms]", "compute_ms_upper_quantile", "{:.2f}"),
    ("compute time std [ms]", "compute_ms_std", "{:.2f}"),
    ("comfort index", "comfort_index", "{:.2f}"),
    ("comfort index of the commanded a", "comfort_index_commanded", "{:.2f}"),
    ("time to pass [s]", "time_to_pass_mean_s", "{:.2f}"),
    ("time in the junction [s]", "junction_time_mean_s", "{:.2f}"),
    ("clairvoyant bound [s]", "clairvoyant_mean_s", "{:.2f}"),
    ("time to pass / clairvoyant bound", "time_to_pass_over_bound_mean", "{:.2f}"),
    ("collisions", "collisions", "{}"),
    ("failures (decision > 1 s)", "failures", "{}"),
    ("red-light violations", "red_light_violations", "{}"),
    ("success rate", "success_rate", "{:.2f}"),
    ("passed by queue ahead at start", "outcomes_by_queue_ahead", format_queue_outcomes),
    ("episodes", "episodes", "{}"),
)


def format_metric(metrics: dict, key: str, fmt: str) -> str:
    """One table cell of aggregate() metrics: '-' when missing (or empty), a time (``*_mean_s``) as mean +- std,
    else ``fmt``: a format string or a function of the value."""
    v = metrics.get(key)
    if callable(fmt):
        return fmt(v) if v else "-"
    std = metrics.get(key.replace("_mean_s", "_std_s")) if key.endswith("_mean_s") else None
    if v is not None and std is not None:
        return f"{v:.2f} +- {std:.2f}"
    return "-" if v is None else fmt.format(v)


def markdown_table(summary: dict) -> str:
    cols = list(summary["per_task"]) + ["overall"]
    data = {**summary["per_task"], "overall": summary["overall"]}
    lines = ["| metric | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for label, key, fmt in TABLE_ROWS:
        lines.append(f"| {label} | " + " | ".join(format_metric(data[c], key, fmt) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def episode_split(tasks: Sequence[str], episodes: int, workers: int) -> list[tuple[str, list[int]]]:
    """The evaluation's jobs as (task, episode numbers): each task's episodes dealt round-robin to ``workers``
    jobs, none empty. Which job runs an episode does not change it (:func:`episode_seed`)."""
    return [(task, eps) for task in tasks for w in range(workers) if (eps := list(range(w, episodes, workers)))]


#: the settings an output folder's episodes were run with: a resumed evaluation must have the same
RESUME_KEYS = (
    "controller",
    "scenario",
    "seed",
    "flow_scale",
    "noise_level",
    "warm_up_s",
    "max_steps",
    "tracker_params",
    "models",
)


def run_settings(
    scenario: str,
    tasks: Sequence[str],
    controller: str,
    seed: int,
    checkpoint: str | None,
    flow_scale: float,
    noise_level: int,
    max_steps: int,
    tracker_params: str | None,
    warm_up_s: float,
) -> dict:
    """The settings of an evaluation that decide its episodes (:data:`RESUME_KEYS`), as ``summary.json`` and
    ``evaluation.json`` record them."""
    return {
        "controller": controller,
        "scenario": scenario,
        "seed": seed,
        "flow_scale": flow_scale,
        "noise_level": noise_level,
        "warm_up_s": warm_up_s,
        "max_steps": max_steps,
        "tracker_params": tracker_params,
        "models": {t: m for t in tasks if (m := model_of(controller, t, checkpoint)) is not None},
    }


def read_episodes(out: Path) -> list[dict]:
    """The records of ``out/episodes.jsonl`` ([] if none); a last line cut off by a killed run is dropped."""
    path = out / "episodes.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # written while the run was killed
            raise ValueError(f"{path}:{i + 1}: not a JSON record") from None
    return records


def check_resume(out: Path, settings: Mapping, tasks: Sequence[str]) -> list[dict]:
    """The records to continue in ``out``, after checking that ``settings`` (:data:`RESUME_KEYS`) and ``tasks``
    are those of the folder's evaluation (``evaluation.json``; ``summary.json`` of a folder written before it).
    A key the folder does not record is not checked. Raises ValueError naming what differs."""
    folder = None
    for name in ("evaluation.json", "summary.json"):
        if (out / name).exists():
            folder = json.loads((out / name).read_text())
            break
    if folder is None:
        raise ValueError(f"--resume {out}: no evaluation there to resume (no evaluation.json or summary.json)")
    differ = [
        f"{k}: folder {folder[k]!r}, now {settings[k]!r}"
        for k in RESUME_KEYS
        if k in folder and k in settings and folder[k] != settings[k]
    ]
    folder_tasks = folder.get("tasks", list(folder.get("per_task", {})))
    if sorted(folder_tasks) != sorted(tasks):
        differ.append(f"tasks: folder {list(folder_tasks)}, now {list(tasks)}")
    if differ:
        raise ValueError(
            f"--resume {out}: this evaluation differs from the folder's ({'; '.join(differ)}); "
            f"resume with the folder's settings, or write to another --out"
        )
    records = read_episodes(out)
    seen = set()
    for r in records:
        key = (r.get("task"), r.get("episode"))
        if key in seen:
            raise ValueError(f"--resume {out}: {key[0]} episode {key[1]} is recorded twice in episodes.jsonl")
        seen.add(key)
    return [r for r in records if r.get("task") in tasks]


def evaluate(
    scenario: str,
    tasks: Sequence[str],
    controller: str,
    episodes: int,
    seed: int,
    out: Path,
    workers: int = 1,
    checkpoint: str | None = None,
    flow_scale: float = 1.0,
    noise_level: int = 0,
    max_steps: int = EPISODE_STEPS,
    progress: bool = True,
    tracker_params: str | None = None,
    warm_up_s: float = EPISODE_WARM_UP_S,
    resume: bool = False,
    bound: bool = True,
) -> dict:
    """Episodes 0..``episodes`` - 1 of every task into ``out`` (``resume``: only those the folder lacks, after
    :func:`check_resume`; and the bound of records without one); returns the summary. ``bound``: each
    episode's clairvoyant bound too."""
    from tqdm import tqdm

    if not 0 <= noise_level <= 6:
        raise ValueError(f"--noise-level must be 0..6, got {noise_level}")
    if seed < 0:
        raise ValueError(f"--seed must be >= 0 (it seeds each episode with the task and episode number), got {seed}")
    if not (math.isfinite(warm_up_s) and warm_up_s >= 0.0):
        raise ValueError(f"--warm-up must be a finite number of seconds >= 0, got {warm_up_s}")
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario

    sc = load_scenario(resolve_config(scenario))
    for task in tasks:
        sc.task(task)  # an unknown task refused here, naming the file, not in every worker
    settings = run_settings(
        scenario, tasks, controller, seed, checkpoint, flow_scale, noise_level, max_steps, tracker_params, warm_up_s
    )
    records = check_resume(out, settings, tasks) if resume else []
    have = {(r["task"], r["episode"]) for r in records}
    todo = {t: [k for k in range(episodes) if (t, k) not in have] for t in tasks}
    backfill = (
        {t: sorted(r["episode"] for r in records if r["task"] == t and "clairvoyant_s" not in r) for t in tasks}
        if bound
        else {t: [] for t in tasks}
    )
    jobs = [
        EvalJob(
            scenario,
            task,
            controller,
            checkpoint,
            [todo[task][i] for i in idx],
            seed,
            flow_scale,
            noise_level,
            max_steps,
            tracker_params,
            warm_up_s,
            bound,
            tuple(backfill[task][w::workers]),
        )
        for task in tasks
        for w in range(workers)
        if (idx := list(range(w, len(todo[task]), workers))) or backfill[task][w::workers]
    ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps({**settings, "tasks": list(tasks)}, indent=2))
    if not resume:
        (out / "episodes.jsonl").write_text("")
    n_new = sum(len(j.episodes) for j in jobs)
    if jobs:
        ctx = mp.get_context("spawn")  # libsumo: one simulation per fresh process
        queue = ctx.Queue()  # the bar moves per episode, also with one worker
        outcomes: dict[str, int] = {}
        with (
            ctx.Pool(min(workers, len(jobs)), initializer=_init_worker, initargs=(queue,)) as pool,
            tqdm(total=n_new, disable=not progress, desc=f"evaluate {controller}") as bar,
            (out / "episodes.jsonl").open("a") as log,
        ):
            pending = pool.map_async(_worker, jobs)
            while not pending.ready() or not queue.empty():
                try:
                    rec = queue.get(timeout=0.5)
                except Empty:
                    continue
                if rec.get("bound_only"):
                    continue  # merged below
                log.write(json.dumps(rec) + "\n")  # kept at once: a run cut off resumes from here
                log.flush()
                outcomes[rec["outcome"]] = outcomes.get(rec["outcome"], 0) + 1
                bar.set_postfix(outcomes, refresh=False)
                bar.update(1)
            results = [r for recs in pending.get() for r in recs]  # re-raises a worker's exception
        bounds = {(r["task"], r["episode"]): r for r in results if r.get("bound_only")}
        for r in records:
            b = bounds.get((r["task"], r["episode"]))
            if b is not None:
                r.update({k: v for k, v in b.items() if k.startswith("clairvoyant")})
        records.extend(r for r in results if not r.get("bound_only"))
    records.sort(key=lambda r: (tasks.index(r["task"]), r["episode"]))
    with (out / "episodes.jsonl").open("w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    summary = {
        **settings,
        "bound": bound,
        "per_task": {t: aggregate([r for r in records if r["task"] == t]) for t in tasks},
        "overall": aggregate(records),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "table.md").write_text(markdown_table(summary))
    return summary


def render(
    scenario: str,
    task: str,
    controller: str,
    episode: int,
    seed: int,
    out: Path,
    checkpoint: str | None = None,
    flow_scale: float = 1.0,
    noise_level: int = 0,
    max_steps: int = EPISODE_STEPS,
    tracker_params: str | None = None,
    warm_up_s: float = EPISODE_WARM_UP_S,
) -> dict:
    """Drive episode ``episode`` of ``task`` again (the evaluation's paired episode: the same traffic, start and
    noise) with the vehicles recorded, and draw it as the demo does: ``out/render/<task>_<episode>.gif`` (the
    animation) and ``.png`` (the time series). Where ``out`` holds an evaluation, the settings must be its
    (:func:`check_resume`) and the drive must end as its record did (else RuntimeError). Returns the record."""
    from idc_bridge.report import animate_episode, plot_episode

    if episode < 0:
        raise ValueError(f"--render needs an episode number >= 0, got {episode}")
    job = EvalJob(
        scenario,
        task,
        controller,
        checkpoint,
        [episode],
        seed,
        flow_scale,
        noise_level,
        max_steps,
        tracker_params,
        warm_up_s,
        bound=False,
    )
    recorded = None
    folder = next(
        (json.loads((out / n).read_text()) for n in ("evaluation.json", "summary.json") if (out / n).exists()), None
    )
    if folder is not None:
        tasks = folder.get("tasks", list(folder.get("per_task", {})))
        if task not in tasks:
            raise ValueError(f"--render: {out} holds no {task} episodes (its tasks: {tasks})")
        records = check_resume(
            out,
            run_settings(
                scenario,
                tasks,
                controller,
                seed,
                checkpoint,
                flow_scale,
                noise_level,
                max_steps,
                tracker_params,
                warm_up_s,
            ),
            tasks,
        )
        recorded = next((r for r in records if r["task"] == task and r["episode"] == episode), None)
    runner = _Episodes(job)
    try:
        rec, log = runner.run(episode, record_vehicles=True)
    finally:
        runner.close()
    if recorded is not None and (recorded["outcome"], recorded["steps"]) != (rec["outcome"], rec["steps"]):
        raise RuntimeError(
            f"--render: {task} episode {episode} ended {rec['outcome']} after {rec['steps']} steps, "
            f"but {out}/episodes.jsonl records {recorded['outcome']} after {recorded['steps']}"
        )
    folder = out / "render"
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{task}_{episode}"
    plot_episode(log, folder / f"{name}.png")
    animate_episode(log, runner.scenario, runner.paths, folder / f"{name}.gif")
    return rec
