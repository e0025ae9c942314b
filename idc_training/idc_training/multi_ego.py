"""Exp. 3 of the seed paper, distributed control: several egos, each driven by its own IDC tracker, in one SUMO.

``python -m idc_training experiment exp3 --episodes 10 --seed 1 --out DIR`` runs :func:`run_multi_ego`, which writes
``DIR/summary.json``, ``DIR/episodes.jsonl`` (one record per ego and episode) and ``DIR/trajectories.png``.

Egos
----
An ego is ``<arm>.<task>``: a trained task (``left``, ``straight``, ``right``; all trained on the south arm) run
from the same lane of another arm. The default set is six egos on three arms::

    south.left  south.straight  south.right  north.left  north.straight  west.right

chosen so that every ego meets another one it observes: the south left turner and the north straight-goer
(unprotected left), the south straight-goer and the north left turner, the south right turner and the north
left turner (both exit east), the north straight-goer and the west right turner (both exit south).

Rotation (how a south-arm tracker drives on another arm)
--------------------------------------------------------
The networks take absolute map coordinates, the route of every slotted vehicle and the light of the ego's
signal group. An ego on arm A runs in its *task frame*: the map rotated about the junction centre by the angle
that carries A onto the south arm. In that frame it is a south-arm ego: its inputs (its state, every other
vehicle's pose and route, every signal group's state) are rotated before its tracker sees them, and its
motion is rotated back before SUMO gets it. This is sound only where the rotation maps the intersection onto
itself, which :func:`symmetry_problems` checks rather than assumes (and :func:`run_multi_ego` refuses an ego
where it finds a problem):

* geometry: every arm has the same lanes (movements, widths), stop line and length, and the junction box is a
  square about the origin, so a rotation by k x 90 deg maps the road, the SUMO network, the candidate paths
  and the road bounds of a south task onto those of the same movement on the image arm;
* traffic: the same flow on a route and on its image (the crossroad has no route overrides);
* route codes: a rotation by +90 deg (south -> east) maps the arm codes d -> r -> u -> l -> d, so a vehicle
  on route ``ud`` (north to south) is, in the frame of an east-arm ego, on ``rl`` (east to west); every route
  is mapped with the arms (``TaskFrame.route_to_task``), so it fills the slots of its task-frame route;
* signals: every group's movements must map onto one group, with the same cycle of states and durations
  up to a shift. A rotation by 180 deg maps ns onto ns: a north-arm ego sees its own light exactly. A
  rotation by +-90 deg maps ns onto ew, whose 25 s green + 5 s yellow + 30 s red is ns's, 30 s later: the
  east/west ego's frame has a signal plan with the ns/ew roles swapped, which is the trained plan shifted
  by half a cycle. The tracker sees light states only (no time to change) and the start times are random
  in the cycle, so that shift does not matter. The right-turn group is always green on every arm.

Step
----
All active egos decide on the same instant (the traffic after the last SUMO step, the other egos at their
current state, which :meth:`SumoSim.vehicles` reports with their route so :func:`build_situation` slots them
like any vehicle of that route); each command goes through F_ego, each ego is moved in SUMO (whose
vehicles react to all of them), SUMO steps once, and every ego is judged in its frame by the single-ego
:class:`EpisodeJudge` (collision, off road, red light, passed; timeout at the step limit). An ego that is
done leaves the simulation; the episode ends when all are done. Start states are the single-ego ones
(:meth:`SamplingEnv.reset`: random along the lead-in, stoppable speed, clear of every vehicle, the egos
placed before included), drawn one ego after the other.

Metrics
-------
A collision is attributed by who is within the collision distance (2.5 m between circle centres) after the
step: ``collisions_among_egos`` counts distinct colliding ego pairs (one per pair and episode; both egos end
with ``collision``), ``collisions_with_traffic`` counts egos that hit a SUMO vehicle (and no ego).
``success_rate`` is over all ego episodes; ``time_to_pass_mean_s`` [s] over those that passed, from the
episode start.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from idc_bridge.episode_log import EpisodeLog
from idc_bridge.sumo_sim import SumoSim, light_names
from idc_control.constraints import ConstraintSettings, overlapping
from idc_control.situation import VehicleArrays
from idc_control.tracker import Tracker, TrackerSettings, load_tracker, load_tracker_settings
from idc_control.vehicle import ego_step
from idc_planning.scenario import Scenario, wrap_angle
from idc_planning.settings import setting

from .config import EnvSettings
from .env import SamplingEnv
from .episode import record_decision

#: Six egos on three arms, each meeting another that it observes (module docstring).
DEFAULT_EGOS = ("south.left", "south.straight", "south.right", "north.left", "north.straight", "west.right")
DT_S = 0.1  # control and SUMO step [s]


@dataclass(frozen=True)
class MultiEgoSettings:
    """Exp. 3 settings."""

    egos: tuple[str, ...] = setting(DEFAULT_EGOS, doc="egos as '<arm>.<task>' (or '<task>': its trained arm)")
    env: EnvSettings = setting(
        EnvSettings(),
        doc="warm-up [s], start-state ranges, flow scale, step limit per "
        "episode [steps of 0.1 s] (as the single-ego evaluation)",
    )
    constraints: ConstraintSettings = setting(ConstraintSettings(), doc="collision distance of the judge [m]")
    plot_episode: int = setting(0, ge=0, doc="episode whose trajectories are drawn (the last if fewer)")


@dataclass(frozen=True)
class EgoSpec:
    """One ego: a trained ``task`` run from ``arm`` (None: the arm it was trained on).

    ``start`` fixes the start state [p_x, p_y, v_lon, v_lat, phi, omega] in the task frame (SI units; tests
    and constructed situations) instead of drawing it; ``checkpoint`` defaults to ``config/models/<task>.pt``.
    """

    task: str
    arm: str | None = None
    checkpoint: str | None = None
    start: tuple[float, ...] | None = None

    @classmethod
    def parse(cls, text: str) -> "EgoSpec":
        arm, _, task = text.rpartition(".")
        return cls(task, arm or None)


# --------------------------------------------------------------------------------------------- frames


def _arm_images(scenario: Scenario, quarter_turns: int) -> dict[str, str | None]:
    """Arm id -> the arm a rotation by ``quarter_turns`` x 90 deg (CCW) about the origin carries it onto."""
    out = {}
    for a in scenario.spec.arms:
        d = a.direction_deg + 90.0 * quarter_turns
        out[a.id] = next(
            (b.id for b in scenario.spec.arms if abs(wrap_angle(math.radians(b.direction_deg - d))) < 1e-6), None
        )
    return out


def _route_images(scenario: Scenario, image: Mapping[str, str]) -> dict[str, str]:
    """Route code -> the code of its image (codes are from-arm code + to-arm code)."""
    code = {a.id: a.code for a in scenario.spec.arms}
    arm_of = {a.code: a.id for a in scenario.spec.arms}
    return {r: code[image[arm_of[r[0]]]] + code[image[arm_of[r[1]]]] for r in scenario.routes}


def _group_cycle(scenario: Scenario, group: str) -> list[tuple[str, float]]:
    """The group's states over one cycle as (state, duration [s]) runs, equal neighbours merged (cyclically)."""
    runs: list[list] = []
    for phase in scenario.spec.signals.plan:
        st = phase.states[group]
        if runs and runs[-1][0] == st:
            runs[-1][1] += phase.duration_s
        else:
            runs.append([st, phase.duration_s])
    if len(runs) > 1 and runs[0][0] == runs[-1][0]:
        runs[0][1] += runs.pop()[1]
    return [(s, float(d)) for s, d in runs]


def _same_cycle(a: list[tuple[str, float]], b: list[tuple[str, float]]) -> bool:
    """Whether ``b`` is ``a`` up to a cyclic shift (durations within 1e-6 s)."""
    if len(a) != len(b):
        return False
    return any(
        all(a[i][0] == b[(i + k) % len(b)][0] and abs(a[i][1] - b[(i + k) % len(b)][1]) < 1e-6 for i in range(len(a)))
        for k in range(len(b))
    )


def symmetry_problems(scenario: Scenario, quarter_turns: int) -> list[str]:
    """Why a rotation by ``quarter_turns`` x 90 deg does not map the intersection, its traffic and its signal
    plan onto themselves (empty: it does; module docstring)."""
    k = quarter_turns % 4
    if k == 0:
        return []
    problems = []
    image = _arm_images(scenario, k)
    for a in scenario.spec.arms:
        b = scenario.arms.get(image[a.id]) if image[a.id] else None
        if b is None:
            problems.append(f"arm {a.id}: no arm at {a.direction_deg + 90 * k:g} deg")
            continue
        if (a.stop_line_m, a.length_m, a.lanes_in, a.lanes_out) != (b.stop_line_m, b.length_m, b.lanes_in, b.lanes_out):
            problems.append(f"arm {a.id} and its image {b.id} differ in lanes, stop line or length")
    jx, jy = scenario.spec.junction.x_range_m, scenario.spec.junction.y_range_m
    box = np.array([[jx[0], jy[0]], [jx[1], jy[1]]])
    c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
    rot = box @ np.array([[c, s], [-s, c]])  # corners rotated by +k x 90 deg
    if not np.allclose(np.sort(rot, axis=0), box):
        problems.append(f"junction box {jx} x {jy} is not symmetric under {90 * k} deg")
    if problems:
        return problems
    t = scenario.spec.traffic
    for r, img in _route_images(scenario, image).items():
        f0, f1 = (t.route_overrides.get(x, t.veh_per_hour_per_lane) for x in (r, img))
        if abs(f0 - f1) > 1e-9:
            problems.append(f"flow of {r} ({f0:g} veh/h) differs from its image {img} ({f1:g} veh/h)")
    for g in scenario.spec.signals.groups:
        targets = set()
        for m in g.movements:
            arm, _, mov = m.partition(".")
            targets.add(scenario.signal_group_of(image[arm], mov))
        if len(targets) != 1:
            problems.append(f"signal group {g.id} maps onto several groups {sorted(targets)}")
        elif not _same_cycle(_group_cycle(scenario, g.id), _group_cycle(scenario, targets.pop())):
            problems.append(f"signal group {g.id} and its image run different cycles")
    return problems


class TaskFrame:
    """The rotation about the junction centre between the map and an ego's task frame.

    ``world = R(theta) task`` with ``theta`` = k x 90 deg carrying the task's trained arm onto the ego's arm.
    Routes and signal groups map with the arms (``route_to_task``: map route index -> task-frame index).
    Raises ValueError where the rotation is no symmetry of the scenario (:func:`symmetry_problems`).
    """

    def __init__(self, scenario: Scenario, trained_arm: str, arm: str) -> None:
        turn = (scenario.arms[arm].direction_deg - scenario.arms[trained_arm].direction_deg) / 90.0
        problems = (
            symmetry_problems(scenario, int(round(turn)))
            if abs(turn - round(turn)) < 1e-6
            else ["the arms are no multiple of 90 deg apart"]
        )
        if problems:
            raise ValueError(
                f"rotating {trained_arm} onto {arm} is no symmetry of {scenario.name}: " + "; ".join(problems)
            )
        self.k = int(round(turn)) % 4
        self.theta = self.k * math.pi / 2
        self.c, self.s = round(math.cos(self.theta)), round(math.sin(self.theta))
        img = _arm_images(scenario, self.k)
        self.route_to_world = _route_images(scenario, img)
        to_task = {w: t for t, w in self.route_to_world.items()}
        self.route_to_task = np.array([scenario.routes[to_task[r]].index for r in scenario.routes], dtype=int)
        self.group_to_world = {}
        for g in scenario.spec.signals.groups:
            a, _, mov = g.movements[0].partition(".")
            self.group_to_world[g.id] = scenario.signal_group_of(img[a], mov)
        self.trained_arm, self.arm = trained_arm, arm

    def to_world(self, x, y, heading):
        """Task-frame position [m] and heading [rad] -> map frame (vectorized)."""
        return self.c * x - self.s * y, self.s * x + self.c * y, wrap_angle(heading + self.theta)

    def to_task(self, x, y, heading):
        """Map-frame position [m] and heading [rad] -> task frame (vectorized)."""
        return self.c * x + self.s * y, -self.s * x + self.c * y, wrap_angle(heading - self.theta)

    def state_to_world(self, ego: np.ndarray) -> np.ndarray:
        """An ego state [p_x, p_y, v_lon, v_lat, phi, omega] in the map frame (body-frame speeds unchanged)."""
        out = np.array(ego, dtype=float)
        out[0], out[1], out[4] = self.to_world(out[0], out[1], out[4])
        return out

    def vehicles_to_task(self, v: VehicleArrays) -> VehicleArrays:
        """Map-frame vehicles in the task frame: poses rotated, routes renumbered as their task-frame routes."""
        if not self.k or not len(v):
            return v
        x, y, h = self.to_task(np.asarray(v.x), np.asarray(v.y), np.asarray(v.heading))
        route = np.asarray(v.route, dtype=int)
        route = np.where(route >= 0, self.route_to_task[np.clip(route, 0, None)], -1)
        return VehicleArrays(x, y, h, v.speed, route, v.length, v.width, v.ids)

    def lights_to_task(self, lights: Mapping[str, tuple[int, float]]) -> dict[str, tuple[int, float]]:
        """Signal group -> (code, time to change) of the map, as the task frame's groups."""
        return {g: lights[w] for g, w in self.group_to_world.items() if w in lights}


class EgoView:
    """The shared :class:`SumoSim` as one ego sees it: in its task frame, with the other egos as vehicles.

    Offers what :class:`SamplingEnv` asks of its simulation (start-state drawing, observing, judging).
    """

    def __init__(self, sim: SumoSim, frame: TaskFrame, ego_id: str) -> None:
        self.sim, self.frame, self.ego_id = sim, frame, ego_id

    def vehicles(self) -> VehicleArrays:
        return self.frame.vehicles_to_task(self.sim.vehicles(self.ego_id))

    def traffic_lights(self) -> dict[str, tuple[int, float]]:
        return self.frame.lights_to_task(self.sim.traffic_lights())

    def light_states(self) -> dict[str, str]:
        return light_names(self.traffic_lights())

    def add_ego(self, x: float, y: float, heading: float, speed: float, route_code: str) -> bool:
        xw, yw, hw = self.frame.to_world(x, y, heading)
        return self.sim.add_ego(xw, yw, hw, speed, self.frame.route_to_world[route_code], ego_id=self.ego_id)

    def move_ego(self, x: float, y: float, heading: float, speed: float) -> bool:
        xw, yw, hw = self.frame.to_world(x, y, heading)
        return self.sim.move_ego(xw, yw, hw, speed, ego_id=self.ego_id)

    def remove_ego(self) -> None:
        self.sim.remove_ego(self.ego_id)

    def remove_vehicles(self, ids) -> None:
        self.sim.remove_vehicles(ids)  # other egos are kept by SumoSim

    def close(self) -> None:  # the owner closes the shared simulation
        pass


# ------------------------------------------------------------------------------------------------ egos


@dataclass
class _Ego:
    """One ego's tracker, environment (task frame) and the state of its current episode."""

    label: str
    spec: EgoSpec
    frame: TaskFrame
    tracker: Tracker
    env: SamplingEnv
    log: EpisodeLog | None = None
    red_before: bool = False
    partners: list[str] = field(default_factory=list)
    world: list = field(default_factory=list)  # map-frame ego states of the episode

    @property
    def sim_id(self) -> str:
        return self.env.sim.ego_id

    def start(self) -> None:
        env = self.env
        if self.spec.start is None:
            env.reset()
        else:
            env.ego, env.path_index, env.steps = np.asarray(self.spec.start, dtype=float), 0, 0
            env.sim.add_ego(env.ego[0], env.ego[1], env.ego[4], env.ego[2], env.ctx.route.code)
        self.tracker.reset()
        self.tracker.set_candidates(env.paths)
        self.log, self.partners, self.world = EpisodeLog(self.label, "timeout", 0), [], []

    def lights(self) -> dict[str, str]:
        return self.env.sim.light_states()

    def act(self) -> None:
        """Decide on the current instant, integrate F_ego and move the ego in SUMO (SUMO is not stepped)."""
        env = self.env
        lights = self.lights()
        d = self.tracker.step(env.ego, env.sim.vehicles(), lights)
        record_decision(self.log, env.steps * DT_S, env.ego, d, lights.get(env.ctx.signal_group, "red"))
        self.world.append(self.frame.state_to_world(env.ego))
        self.red_before = env.judge.red_wall(env.ego, lights)
        u = env.scaling.to_physical(np.clip(env.scaling.to_normalized(d.command), -1.0, 1.0))
        env.ego = ego_step(env.ego, u, env.ctx.vehicle)
        env.sim.move_ego(env.ego[0], env.ego[1], env.ego[4], env.ego[2])

    def judge(self) -> str | None:
        """The outcome after the SUMO step (None: goes on); a collision records who was hit. The ego stays in
        SUMO (the others are judged against it too) until :meth:`finish`."""
        env = self.env
        env.steps += 1
        veh = env.sim.vehicles()
        outcome = env.judge.judge(env.ego, veh, self.red_before)
        if outcome == "collision":
            hit = overlapping(env.ego, veh.x, veh.y, veh.heading, env.collision.collision_distance_m, env.collision)
            self.partners = [veh.ids[i] for i in hit]
        elif outcome is None and env.steps >= env.settings.max_episode_steps:
            outcome = "timeout"
        if outcome is not None:
            self.log.outcome, self.log.steps = outcome, env.steps
        return outcome

    def finish(self) -> None:
        """Leave the simulation after the episode ended."""
        self.world.append(self.frame.state_to_world(self.env.ego))
        self.env.end_episode()

    def record(self, episode: int, egos: set[str]) -> dict:
        """The episode's record: :meth:`EpisodeLog.summary` plus who the ego is and whom it hit."""
        log = self.log
        rec = log.summary()
        among = sorted(p for p in self.partners if p in egos)
        with_ego = bool(among)
        rec.update(
            {
                "episode": episode,
                "ego": self.label,
                "ego_sim_id": self.sim_id,
                "task": self.spec.task,
                "arm": self.frame.arm,
                "route": self.frame.route_to_world[self.env.ctx.route.code],
                "collided_with": None if log.outcome != "collision" else ("ego" if with_ego else "traffic"),
                "hit_egos": among,
                "hit_traffic": sorted(p for p in self.partners if p not in egos),
                "start_task_frame": log.ego[0] if log.ego else None,
            }
        )
        return rec


def _labels(specs: Sequence[EgoSpec], scenario: Scenario) -> list[str]:
    out, seen = [], {}
    for sp in specs:
        base = f"{sp.arm or _trained_arm(scenario, sp.task)}.{sp.task}"
        seen[base] = seen.get(base, 0) + 1
        out.append(base if seen[base] == 1 else f"{base}#{seen[base]}")
    return out


def _trained_arm(scenario: Scenario, task: str) -> str:
    return scenario.lanes[scenario.task(task).entry_lane].arm


def make_egos(
    scenario: Scenario,
    specs: Sequence[EgoSpec],
    sim: SumoSim,
    settings: MultiEgoSettings,
    seed: int,
    tracker_settings: TrackerSettings = TrackerSettings(),
) -> list[_Ego]:
    """Tracker (with ``tracker_settings``), task frame and environment (sharing ``sim``) per ego; refuses a
    rotation that is not a symmetry."""
    from idc_control.checkpoint import shipped_model
    from idc_planning.planner import pregenerated_paths

    egos = []
    for i, (sp, label) in enumerate(zip(specs, _labels(specs, scenario))):
        trained = _trained_arm(scenario, sp.task)
        frame = TaskFrame(scenario, trained, sp.arm or trained)
        ckpt = sp.checkpoint or str(shipped_model(sp.task))
        tracker = load_tracker(ckpt, scenario, sp.task, tracker_settings)
        view = EgoView(sim, frame, "ego_" + label.replace(".", "_").replace("#", "_"))
        env = SamplingEnv(
            tracker.ctx,
            pregenerated_paths(scenario, sp.task),
            settings.env,
            settings.constraints,
            seed=seed * 1000 + 17 * i + 1,
            sim=view,
        )
        egos.append(_Ego(label, sp, frame, tracker, env))
    return egos


def run_episode_multi(egos: Sequence[_Ego], episode: int = 0) -> list[dict]:
    """One episode with all ``egos`` at once (start states drawn one after the other); a record per ego."""
    sim = egos[0].env.sim.sim
    ids = {e.sim_id for e in egos}
    for e in egos:
        e.start()
    active = list(egos)
    while active:
        for e in active:
            e.act()
        sim.step()
        # judge all before any leaves: a collision between two egos ends both
        done = [e for e in active if e.judge() is not None]
        for e in done:
            e.finish()
        active = [e for e in active if e not in done]
    return [e.record(episode, ids) for e in egos]


# ----------------------------------------------------------------------------------------------- run


def _as_specs(tasks_or_egos, settings: MultiEgoSettings) -> list[EgoSpec]:
    items = settings.egos if tasks_or_egos is None else tasks_or_egos
    return [x if isinstance(x, EgoSpec) else EgoSpec.parse(str(x)) for x in items]


def aggregate_multi(records: Sequence[dict], egos_per_episode: int) -> dict:
    """Exp. 3 metrics over per-ego records (module docstring)."""
    n = len(records)
    pairs = {(r["episode"], *sorted((r["ego_sim_id"], h))) for r in records for h in r["hit_egos"]}
    passed = [r["time_to_pass_s"] for r in records if r["passed"]]
    episodes = sorted({r["episode"] for r in records})
    out = {
        "episodes": len(episodes),
        "egos_per_episode": egos_per_episode,
        "ego_episodes": n,
        "collisions_among_egos": len(pairs),
        "collisions_with_traffic": sum(r["collided_with"] == "traffic" for r in records),
        "egos_in_collision": sum(r["outcome"] == "collision" for r in records),
        "success_rate": sum(r["passed"] for r in records) / n if n else None,
        "all_passed_rate": (
            sum(all(r["passed"] for r in records if r["episode"] == ep) for ep in episodes) / len(episodes)
        )
        if episodes
        else None,
        "time_to_pass_mean_s": float(np.mean(passed)) if passed else None,
        "time_to_pass_std_s": float(np.std(passed)) if passed else None,
        "red_light_violations": sum(r["red_light_violations"] for r in records),
        "outcomes": {k: sum(r["outcome"] == k for r in records) for k in sorted({r["outcome"] for r in records})},
        "tracker_ms_p99_max": max((r["tracker_ms_p99"] for r in records), default=None),
    }
    per_ego = {}
    for label in dict.fromkeys(r["ego"] for r in records):
        rs = [r for r in records if r["ego"] == label]
        tp = [r["time_to_pass_s"] for r in rs if r["passed"]]
        per_ego[label] = {
            "task": rs[0]["task"],
            "arm": rs[0]["arm"],
            "route": rs[0]["route"],
            "episodes": len(rs),
            "outcomes": {k: sum(r["outcome"] == k for r in rs) for k in sorted({r["outcome"] for r in rs})},
            "success_rate": sum(r["passed"] for r in rs) / len(rs),
            "collisions_with_egos": sum(r["collided_with"] == "ego" for r in rs),
            "collisions_with_traffic": sum(r["collided_with"] == "traffic" for r in rs),
            "time_to_pass_mean_s": float(np.mean(tp)) if tp else None,
            "shield_rate": float(np.mean([r["shield_rate"] for r in rs])),
            "tracker_ms_p99": float(np.max([r["tracker_ms_p99"] for r in rs])),
        }
    out["per_ego"] = per_ego
    return out


def plot_trajectories(
    scenario: Scenario,
    trajectories: Mapping[str, np.ndarray],
    records: Sequence[dict],
    out: Path,
    extent_m: float = 60.0,
    tick_s: float = 2.0,
) -> Path:
    """The egos' map-frame paths of one episode (dots every ``tick_s`` [s]) and their speeds over time."""
    import matplotlib.pyplot as plt

    from idc_planning.plotting import draw_scenario

    fig, (ax, av) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw={"width_ratios": [1.1, 1]})
    draw_scenario(ax, scenario)
    marker = {"passed": ">", "collision": "X", "off_road": "s", "red_light": "D", "timeout": "o"}
    every = max(1, int(round(tick_s / DT_S)))
    for i, ((label, xs), rec) in enumerate(zip(trajectories.items(), records)):
        xs, color = np.asarray(xs), plt.cm.tab10.colors[i % 10]
        if not len(xs):
            continue
        t = np.arange(len(xs)) * DT_S
        ax.plot(
            xs[:, 0],
            xs[:, 1],
            color=color,
            lw=1.8,
            zorder=5,
            label=f"{label} ({rec['route']}): {rec['outcome']}"
            + (f" {rec['time_to_pass_s']:.1f} s" if rec["passed"] else ""),
        )
        ax.plot(xs[::every, 0], xs[::every, 1], ".", color=color, ms=5, zorder=6)
        ax.plot(*xs[0, :2], "o", color=color, mec="k", ms=7, zorder=7)
        ax.plot(*xs[-1, :2], marker.get(rec["outcome"], "o"), color=color, mec="k", ms=9, zorder=7)
        av.plot(t, xs[:, 2], color=color, label=label)
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m, extent_m)
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(f"episode {records[0]['episode']}: ego paths (dots every {tick_s:g} s)")
    av.set_xlabel("time [s]")
    av.set_ylabel("speed v_lon [m/s]")
    av.grid(alpha=0.3)
    av.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def run_multi_ego(
    scenario: Scenario | str,
    tasks_or_egos: Sequence[str | EgoSpec] | None,
    episodes: int,
    seed: int,
    out_dir: str | Path,
    settings: MultiEgoSettings = MultiEgoSettings(),
    cache_dir: str | Path | None = None,
    progress: bool = True,
    tracker_params: str | Path | None = None,
) -> dict:
    """Exp. 3: ``episodes`` episodes of all egos at once in one SUMO (libsumo: one per process).

    ``tasks_or_egos``: ``'<arm>.<task>'`` strings, tasks, or :class:`EgoSpec`; None: ``settings.egos``.
    ``tracker_params``: a tracker parameter file (``config/tracker.yaml``) every ego's tracker uses (None: the
    built-in settings, as ``evaluate``).
    Writes ``out_dir/summary.json`` (:func:`aggregate_multi` + the set-up), ``out_dir/episodes.jsonl`` and
    ``out_dir/trajectories.png`` (episode ``settings.plot_episode``); returns the summary.
    """
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario
    from idc_planning.settings import to_mapping

    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(resolve_config(scenario))
    specs = _as_specs(tasks_or_egos, settings)
    if not specs or episodes < 1:
        raise ValueError(f"need at least one ego and one episode, got {len(specs)} and {episodes}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tracker_settings = load_tracker_settings(tracker_params)
    t0 = time.perf_counter()
    sim = SumoSim(scenario, seed=seed, cache_dir=cache_dir, flow_scale=settings.env.flow_scale)
    records: list[dict] = []
    plotted = min(settings.plot_episode, episodes - 1)
    try:
        egos = make_egos(scenario, specs, sim, settings, seed, tracker_settings)
        sim.warm_up(settings.env.warm_up_s)
        for ep in range(episodes):
            recs = run_episode_multi(egos, ep)
            records.extend(recs)
            if ep == plotted:
                plot = plot_trajectories(
                    scenario, {e.label: np.asarray(e.world) for e in egos}, recs, out / "trajectories.png"
                )
            if progress:
                print(f"episode {ep}: " + ", ".join(f"{r['ego']} {r['outcome']}" for r in recs), flush=True)
        sumo_events = {}
        for ev in sim.events:
            sumo_events[ev.kind] = sumo_events.get(ev.kind, 0) + 1
    finally:
        sim.close()
    summary = aggregate_multi(records, len(specs))
    summary.update(
        {
            "experiment": "exp3",
            "scenario": scenario.name,
            "seed": seed,
            "egos": [e.label for e in egos],
            "rotation_deg": {e.label: 90 * e.frame.k for e in egos},
            "checkpoints": {e.label: e.spec.checkpoint or f"config/models/{e.spec.task}.pt" for e in egos},
            "settings": to_mapping(settings),
            "tracker_params": None if tracker_params is None else str(tracker_params),
            "sumo_events": sumo_events,
            "plot": str(plot),
            "plotted_episode": plotted,
            "wall_s": time.perf_counter() - t0,
        }
    )
    with (out / "episodes.jsonl").open("w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
