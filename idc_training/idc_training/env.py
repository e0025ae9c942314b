"""Sampling environment: SUMO traffic (libsumo) around an ego driven by the current policy through F_ego.

An episode draws a candidate path and an initial ego state on the lead-in (a configurable share, at the
configured states of the ego's light (green by default), inside the junction instead), places the ego into running
traffic (never overlapping another vehicle), then steps: observe (the shared :func:`build_situation`),
act, integrate the ego model, move the ego in SUMO so that traffic reacts, step SUMO. Episodes end on
collision, leaving the road, entering on red, passing the junction, or the step limit. The same loop,
without exploration noise, is the closed-loop evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from idc_bridge.sumo_sim import SumoSim
from idc_control.constraints import ConstraintSettings, overlapping
from idc_control.outcome import EpisodeJudge, collision_report, unavoidable_ahead, unavoidable_behind
from idc_control.situation import Situation, TaskContext, VehicleArrays, build_situation
from idc_control.right_of_way import red_wall_active
from idc_control.encoder import encode
from idc_control.vehicle import ActionScaling, ego_step
from idc_planning.path import Path, stack_paths

from .config import EnvSettings

#: Start states keep this circle distance to everyone: no episode starts inside a conflict [m].
START_CLEARANCE_M = 4.0
Outcome = str  # passed | collision | off_road | red_light | timeout


@dataclass
class EpisodeResult:
    outcome: Outcome
    steps: int
    path_index: int
    time_to_pass_s: float | None


class SamplingEnv:
    def __init__(
        self,
        ctx: TaskContext,
        paths: Sequence[Path],
        settings: EnvSettings = EnvSettings(),
        constraints: ConstraintSettings = ConstraintSettings(),
        seed: int = 0,
        cache_dir: str | None = None,
        sim: SumoSim | None = None,
    ) -> None:
        self.ctx, self.paths, self.settings = ctx, list(paths), settings
        self.collision = constraints
        self.judge = EpisodeJudge(ctx, constraints)
        self.arrays = stack_paths(self.paths)
        self.rng = np.random.default_rng(seed)
        self.scaling = ActionScaling.from_vehicle(ctx.vehicle)
        self._cache_dir, self._owns_sim = cache_dir, sim is None
        if sim is None:
            self.sim = SumoSim(ctx.scenario, seed=seed, cache_dir=cache_dir, flow_scale=settings.flow_scale)
            self.sim.warm_up(settings.warm_up_s)
        else:  # shared with other egos, seen in this task's frame (multi_ego); started by its owner
            self.sim = sim
        self.ego: np.ndarray | None = None
        self.steps = 0
        self.path_index = 0
        self.total_steps = 0
        self.last_collision: dict | None = None  # collision_report of the last step, if it was a collision

    # ------------------------------------------------------------------ episode
    def restart_traffic(self, seed: int, warm_up_s: float, phase_spread_s: float = 0.0) -> float:
        """Fresh traffic for the next episode: a new SUMO simulation seeded ``seed``, warmed up without the ego
        for ``warm_up_s`` plus a uniform draw from [0, ``phase_spread_s``) [s] (one signal cycle spreads the
        start over the plan's phases), and the start-state draws reseeded from ``seed``. The episode that
        follows then depends on ``seed`` alone, not on the episodes before it or on how a controller drove
        them: the evaluation's paired episodes. Returns the warm-up [s]."""
        if self.ego is not None:
            raise RuntimeError("restart_traffic between episodes only: the ego of this episode is still driving")
        if not self._owns_sim:
            raise RuntimeError("this environment shares its SUMO with other egos (multi_ego): its owner restarts it")
        self.rng = np.random.default_rng(seed)
        warm = warm_up_s + (self.rng.uniform(0.0, phase_spread_s) if phase_spread_s > 0.0 else 0.0)
        self.sim.close()
        self.sim = SumoSim(self.ctx.scenario, seed=seed, cache_dir=self._cache_dir, flow_scale=self.settings.flow_scale)
        self.sim.warm_up(warm)
        return warm

    def _vehicles(self) -> VehicleArrays:
        return self.sim.vehicles()

    def reset(self) -> None:
        s, ctx = self.settings, self.ctx
        entry = ctx.entry_lane
        in_junction = (
            s.start_in_junction_fraction > 0.0
            and self.rng.random() < s.start_in_junction_fraction
            and self.sim.light_states().get(ctx.signal_group, "red") in s.start_in_junction_lights
        )
        for _ in range(20):
            k = int(self.rng.integers(len(self.paths)))
            path = self.paths[k]
            # arc length of the stop line on this path = lead-in length: its first point is lead_in before.
            stop_s = float(np.dot(entry.end - path.xy[0], entry.direction))
            if in_junction:  # anywhere between the stop line and this path's exit line
                exit_start = ctx.scenario.lanes[ctx.spec.exit_lanes[k]].start
                exit_s = float(path.s[int(path.nearest_segment(exit_start[None])[0])])
                start_s = self.rng.uniform(stop_s, max(exit_s, stop_s))
            else:
                start_s = max(stop_s - self.rng.uniform(*s.start_before_stop_m), 0.0)
            xy, heading, _ = path.at_arc_length(np.array([start_s]))
            n_left = np.array([-math.sin(heading[0]), math.cos(heading[0])])
            pos = xy[0] + n_left * self.rng.uniform(-s.start_lateral_m, s.start_lateral_m)
            phi = heading[0] + self.rng.uniform(-s.start_heading_rad, s.start_heading_rad)
            v = self.rng.uniform(*s.start_speed_mps)
            ego = np.array([pos[0], pos[1], v, 0.0, phi, 0.0])
            ego[2] = self._stoppable_speed(ego)
            blocking = self._blocking(ego)
            if not blocking:
                break
        if blocking:
            # A queue fills the whole start area (the unprotected left lane often does at 800 veh/h): the
            # ego takes the place of the vehicles it would overlap (or that could not stop behind it), so no
            # episode starts in a collision.
            self.sim.remove_vehicles(blocking)
        self.ego, self.path_index, self.steps = ego, k, 0
        self.sim.add_ego(ego[0], ego[1], ego[4], ego[2], ctx.route.code)

    def _stoppable_speed(self, ego: np.ndarray) -> float:
        """The start speed, lowered until full braking avoids every vehicle ahead and, while the ego's light is
        red or yellow, stops it before the stop line (no doomed starts: a start at red 5 m before the line at
        8 m/s enters on red whatever the controller does)."""
        veh = self._vehicles()
        light = self.sim.light_states().get(self.ctx.signal_group, "red")
        for v0 in (ego[2], 0.5 * ego[2], 0.25 * ego[2], 0.0):
            x = ego.copy()
            x[2] = v0
            if len(unavoidable_ahead(x, veh, self.ctx, self.collision)):
                continue
            # before the line (the red wall would stand) but unable to stop at yellow_decel: the light would win
            if (
                light in ("red", "yellow")
                and red_wall_active(self.ctx, x, "red")
                and not red_wall_active(self.ctx, x, "yellow")
            ):
                continue
            return float(v0)
        return 0.0

    def _blocking(self, ego: np.ndarray) -> list[str]:
        """Vehicles that make ``ego`` an infeasible start: overlapping it, or behind it unable to stop."""
        veh = self._vehicles()
        hit = overlapping(ego, veh.x, veh.y, veh.heading, START_CLEARANCE_M, self.collision)
        hit = np.union1d(hit, unavoidable_behind(ego, veh, self.ctx, self.collision)).astype(int)
        return [veh.ids[i] for i in hit]

    def observe(self) -> Situation:
        return build_situation(
            self.ctx, self.ego, self._vehicles(), self.sim.light_states(), self.arrays, self.path_index
        )

    def step(self, action: np.ndarray) -> Outcome | None:
        """Apply a normalized action; returns the outcome if the episode ended."""
        red_before = self.judge.red_wall(self.ego, self.sim.light_states())
        u = self.scaling.to_physical(np.clip(action, -1.0, 1.0))
        self.ego = ego_step(self.ego, u, self.ctx.vehicle)
        self.sim.move_ego(self.ego[0], self.ego[1], self.ego[4], self.ego[2])
        self.sim.step()
        self.steps += 1
        self.total_steps += 1
        vehicles = self._vehicles()
        outcome = self.judge.judge(self.ego, vehicles, red_before)
        self.last_collision = (
            collision_report(self.ego, vehicles, self.ctx, self.collision) if outcome == "collision" else None
        )
        if outcome is None and self.steps >= self.settings.max_episode_steps:
            return "timeout"
        return outcome

    def end_episode(self) -> None:
        self.sim.remove_ego()
        self.ego = None

    def run(
        self,
        policy: Callable[[np.ndarray], np.ndarray],
        n_steps: int | None = None,
        n_episodes: int | None = None,
        noise: float = 0.0,
        record: Callable[[Situation], None] | None = None,
    ) -> list[EpisodeResult]:
        """Drive ``n_steps`` steps (continuing the current episode) or ``n_episodes`` whole episodes."""
        results: list[EpisodeResult] = []
        done_steps = 0
        while True:
            if n_steps is not None and done_steps >= n_steps:
                return results
            if n_episodes is not None and len(results) >= n_episodes:
                return results
            if self.ego is None:
                self.reset()
            sit = self.observe()
            if record is not None:
                record(sit)
            obs = encode(self.ctx, sit, self.arrays)
            a = policy(obs)
            if noise > 0:
                a = a + self.rng.normal(0.0, noise, size=2)
            outcome = self.step(a)
            done_steps += 1
            if outcome is not None:
                results.append(
                    EpisodeResult(
                        outcome, self.steps, self.path_index, self.steps * 0.1 if outcome == "passed" else None
                    )
                )
                self.end_episode()

    def close(self) -> None:
        self.sim.close()


def summarize(results: Sequence[EpisodeResult]) -> dict[str, float]:
    n = max(len(results), 1)
    count = lambda k: sum(r.outcome == k for r in results)  # noqa: E731
    passed = [r.time_to_pass_s for r in results if r.outcome == "passed"]
    return {
        "episodes": len(results),
        "success_rate": count("passed") / n,
        "collision_rate": count("collision") / n,
        "off_road_rate": count("off_road") / n,
        "red_light_rate": count("red_light") / n,
        "timeout_rate": count("timeout") / n,
        "time_to_pass_mean_s": float(np.mean(passed)) if passed else None,
    }
