"""The tracker core (seed paper Algorithm 3): select a path with the critic, act with the actor, shield.

:meth:`Tracker.step` is the whole 10 Hz computation on plain numpy inputs; the ROS node only converts
messages and calls it. Every candidate's observation is the training encoder's
(:func:`~idc_control.situation.build_situation` + :func:`~idc_control.encoder.encode`), computed in one
compiled call (:class:`~idc_control.encoder.CandidateObserver`, tested equal), the critic values
them in one batch, the lowest value wins
(with a switching hysteresis), the actor acts on it, an optional lateral acceleration governor
(:mod:`~idc_control.lateral_governor`) may soften the action, and the QP shield makes it safe. The
:class:`Decision` carries what a person needs to understand the command.

Invalid input (a non-finite ego state, no candidates) gives the controlled stop: strongest braking with
the last steering command held. Output is always finite and inside the actuator limits.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import numpy as np

from idc_planning.path import Path, PathArrays, stack_paths
from idc_planning.scenario import wrap_angle
from idc_planning.settings import from_mapping, setting

from .checkpoint import Policy, checked_policy, read_checkpoint
from .constraints import ConstraintSettings, RoadBounds, first_overlap
from .encoder import CandidateObserver, advance_segments
from .inputs import TrackMemory, check_vehicles, clean_lights, read_vehicles
from .lateral_governor import (
    GovernorSettings,
    governed_acceleration,
    governed_steering,
    path_steering_need,
    pursuit_steering,
    speed_ceiling,
)
from .shield import SafetyShield, ShieldResult, ShieldSettings, Status
from .situation import (
    FOLLOWER_CONE_RAD,
    FOLLOWER_LATERAL_M,
    EncoderSettings,
    TaskContext,
    VehicleArrays,
    VehicleFields,
    nearby_slots,
    vehicle_fields,
)
from .right_of_way import crossing_on_red, yield_barrier
from .vehicle import ActionScaling

STOP_LOOKAHEAD_S = 1.0  # the path-keeping controlled stop aims at the path this far ahead [s]
BRAKE_RELEASE_MPS = 0.1  # a shield stop (fallback) holds until the policy's action passes or below this [m/s]


@dataclass(frozen=True)
class TrackerSettings:
    hysteresis: float = setting(0.1, ge=0.0, doc="switch path only if its value is lower by this much")
    shield_enabled: bool = setting(True, doc="pass the actor's action through the QP shield")
    max_speed_mps: float = setting(25.0, gt=0.0, doc="ego speeds beyond this are out of the envelope [m/s]")
    max_lateral_speed_mps: float = setting(5.0, gt=0.0, doc="|v_lat| beyond this is out of the envelope [m/s]")
    max_yaw_rate_rps: float = setting(2.0, gt=0.0, doc="|omega| beyond this is out of the envelope [rad/s]")
    max_distance_m: float = setting(2000.0, gt=0.0, doc="positions this far from the junction are invalid [m]")
    hold_missing_s: float = setting(
        0.5,
        ge=0.0,
        le=2.0,
        doc="a vehicle that vanishes from the input is kept this long, moved on at its last "
        "speed and heading [s] (idc_control.inputs.TrackMemory); 0 = off",
    )
    max_steering_rate_rps: float = setting(
        0.0,
        ge=0.0,
        doc="front-wheel angle rate the command keeps [rad/s] (0: none); the car's command gate "
        "limits it anyway, and a shield that knows it predicts what the car will do",
    )
    stop_steering: Literal["hold", "path"] = setting(
        "path",
        doc="front-wheel angle of the shield's controlled stop, and of the stop its stopping condition "
        "checks: path (a pure-pursuit arc, 1 s ahead, back onto the candidate the ego is laterally "
        "nearest to when the stop begins, kept until it ends) or hold (the last command's)",
    )
    shield: ShieldSettings = setting(ShieldSettings())
    governor: GovernorSettings = setting(GovernorSettings())
    constraints: ConstraintSettings = setting(ConstraintSettings())


@dataclass
class Decision:
    """One cycle's result: the command and why."""

    command: np.ndarray  # (2,) [front-wheel angle rad, acceleration m/s^2], safe, finite, within limits
    raw_action: np.ndarray  # (2,) the actor's action (physical)
    values: np.ndarray  # (K,) critic value of every candidate
    chosen: int  # index of the selected candidate (-1 if none)
    chosen_id: str
    switched: bool
    shield_status: str  # pass | corrected | fallback | disabled | stop
    horizon: np.ndarray  # (n+1, 6) predicted ego states under the command sequence
    command_horizon: np.ndarray  # (n, 2)
    compute_s: float
    stop_reason: str | None = None
    timings: dict = field(default_factory=dict)
    governed: bool = False  # the lateral acceleration governor changed the actor's action before the shield
    input_events: dict = field(default_factory=dict)  # input rules applied this cycle (idc_control.inputs)


#: Parameters of the tracker node that are not :class:`TrackerSettings` (inputs, rate, timeouts, models).
NODE_PARAMETERS = (
    "scenario_file",
    "task",
    "models_dir",
    "checkpoint_pattern",
    "manifest_file",
    "rate_hz",
    "ego_timeout_s",
    "vehicles_timeout_s",
    "lights_timeout_s",
    "future_stamp_tolerance_s",
    "use_sim_time",
    "gc",
)


def load_tracker_settings(path) -> TrackerSettings:
    """The :class:`TrackerSettings` in a tracker parameter file (``config/tracker.yaml``: the ``ros__parameters``
    of its ``/**`` or ``tracker`` sections, see :func:`~idc_planning.settings.node_parameters`, or a bare
    mapping), validated; the node's own parameters are skipped, any other unknown key is an error naming the
    file and key. Lets an evaluation run what the car runs. ``path`` None (or empty): the built-in settings."""
    from idc_planning.settings import load_yaml, node_parameters

    if not path:
        return TrackerSettings()

    data = node_parameters(load_yaml(path) or {}, "tracker", source=str(path))
    if not isinstance(data, Mapping):
        return from_mapping(TrackerSettings, data, source=str(path))  # raises: not a mapping
    return from_mapping(TrackerSettings, {k: v for k, v in data.items() if k not in NODE_PARAMETERS}, source=str(path))


def encoder_settings_of(meta: dict, source: str = "checkpoint") -> EncoderSettings:
    """The encoder settings a policy was trained with (from its checkpoint's training config). A checkpoint from
    before yield walls (its observation names none) was trained without them: ``yield_wall`` off."""
    enc = dict(meta.get("training", {}).get("encoder") or {})
    if "yield_walls" not in meta.get("observation", {}):
        enc["yield_wall"] = False
    return from_mapping(EncoderSettings, enc, source=f"{source}: encoder")


def load_tracker(
    checkpoint, scenario, task: str, settings: TrackerSettings = TrackerSettings(), manifest=None
) -> "Tracker":
    """A tracker for ``task`` of ``scenario`` from a checkpoint; refuses (CheckpointError) a mismatch, and with
    ``manifest`` (a SHA-256 manifest file) a checkpoint whose digest it does not list."""
    data = read_checkpoint(checkpoint, manifest)  # one read: metadata and weights are of the same bytes
    ctx = TaskContext(scenario, task, encoder_settings_of(data["meta"], str(checkpoint)))
    return Tracker(ctx, checked_policy(data, ctx, str(checkpoint)), settings)


class Tracker:
    def __init__(self, ctx: TaskContext, policy: Policy, settings: TrackerSettings = TrackerSettings()) -> None:
        self.ctx, self.policy, self.settings = ctx, policy, settings
        self.scaling = ActionScaling(tuple(policy.meta["action_scale"]), tuple(policy.meta["action_offset"]))
        self.shield = SafetyShield(
            ctx.vehicle, RoadBounds.for_task(ctx.scenario, ctx.task), settings.constraints, settings.shield
        )
        self.paths: list[Path] = []
        self.arrays: PathArrays | None = None
        self.observer: CandidateObserver | None = None
        self.segments: np.ndarray | None = None
        self.ceilings: list[np.ndarray] = []
        self.curvatures: list[np.ndarray] = []
        self.stop_paths: list[tuple] = []  # per candidate, the path a controlled stop follows (shield.stop_path)
        self.input_counts: dict[str, int] = {}  # input rules applied since start (idc_control.inputs)
        self.memory = TrackMemory(settings.hold_missing_s, self.shield.dt)
        self.reset()  # chosen, stop_path (the candidate a path-keeping stop follows; -1: none), last_command
        self.ref_index = ctx.layout.names.index("ref.delta_p")  # then delta_phi, in an observation row

    def reset(self) -> None:
        """A new drive (an evaluation episode, the ego placed somewhere else): forget the path selection, a
        controlled stop's path and the last command, so that the shield's steering-rate limit and a held stop
        angle start from the wheels straight, as in a fresh tracker. ``set_candidates`` keeps the last command:
        on the car new candidates arrive while it drives."""
        self.chosen = -1
        self.stop_path = -1
        self.memory.reset()
        self.braking = False  # a shield stop is in progress (see BRAKE_RELEASE_MPS)
        self.last_command = np.array([0.0, self.ctx.vehicle.a_min])

    def set_candidates(self, paths: Sequence[Path]) -> None:
        """New candidate paths (e.g. from ``/idc/candidate_paths``); resets the path selection."""
        self.paths = list(paths)
        self.arrays = stack_paths(self.paths) if self.paths else None
        self.observer = CandidateObserver(self.ctx, self.arrays) if self.arrays is not None else None
        governor = self.settings.governor
        on = governor.enabled_for(self.ctx.task)
        self.ceilings = [speed_ceiling(p, governor) for p in self.paths] if on else []
        self.curvatures = [p.curvature for p in self.paths]
        self.stop_paths = [self.shield.stop_path(p.xy, p.heading, p.curvature, STOP_LOOKAHEAD_S) for p in self.paths]
        self.segments = None
        self.chosen = -1
        self.stop_path = -1

    def stop(self, ego: np.ndarray | None, reason: str, t0: float | None = None) -> Decision:
        """The controlled stop: strongest braking, steering held at the last command."""
        p = self.ctx.vehicle
        delta = (
            float(np.clip(self.last_command[0], -p.delta_max, p.delta_max))
            if np.isfinite(self.last_command[0])
            else 0.0
        )
        u = np.array([delta, p.a_min])
        n = self.settings.shield.steps
        horizon = np.zeros((n + 1, 6))
        if ego is not None and self.envelope_problem(np.asarray(ego, float)) is None:
            horizon = self.shield.rollout(np.asarray(ego, float), np.tile(u, (n, 1)))
        self.last_command = u
        k = len(self.paths)
        return Decision(
            u,
            u.copy(),
            np.full(k, np.nan),
            self.chosen,
            self._id(self.chosen),
            False,
            "stop",
            horizon,
            np.tile(u, (n, 1)),
            time.perf_counter() - t0 if t0 else 0.0,
            reason,
        )

    def envelope_problem(self, ego: np.ndarray) -> str | None:
        """Why ``ego`` is outside the envelope the models are valid in, or None."""
        s = self.settings
        if not np.isfinite(ego).all():
            return f"ego state invalid: {ego.tolist()}"
        if abs(ego[0]) > s.max_distance_m or abs(ego[1]) > s.max_distance_m:
            return f"ego position out of envelope ({ego[0]:.1f}, {ego[1]:.1f}) m"
        if not -1.0 <= ego[2] <= s.max_speed_mps:
            return f"ego speed out of envelope ({ego[2]:.2f} m/s)"
        if abs(ego[3]) > s.max_lateral_speed_mps or abs(ego[5]) > s.max_yaw_rate_rps:
            return f"ego lateral motion out of envelope (v_lat {ego[3]:.2f} m/s, omega {ego[5]:.2f} rad/s)"
        return None

    def _shield_vehicles(
        self, ego: np.ndarray, fields: VehicleFields, lights: Mapping[str, str]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slots (M, 4), curvatures (M,) [1/m] and crossing-on-red flags (M,) (:func:`crossing_on_red`) of what
        the shield checks: the red-light virtual vehicles and either every nearby real vehicle
        (``ShieldSettings.all_vehicles``, as :func:`~idc_control.situation.nearby_vehicles` selects them) or
        the networks' interested slots (of the last observation; no flags)."""
        s, n, obs = self.settings.shield, self.ctx.n_interested, self._current_observer()
        if not s.all_vehicles:
            others, curv = obs.slots, obs.curvature
            on_red = np.zeros(len(others), dtype=bool)
        else:
            n_red = obs.slots.shape[0] - n
            others, curv = np.empty((len(fields[0]) + n_red, 4)), np.empty(len(fields[0]) + n_red)
            source = np.empty(len(fields[0]), dtype=np.int64)
            m = nearby_slots(
                ego,
                *fields,
                self.ctx.route_curvature,
                s.observe_radius_m,
                FOLLOWER_LATERAL_M,
                math.cos(FOLLOWER_CONE_RAD),
                others,
                curv,
                source,
            )
            others[m : m + n_red], curv[m : m + n_red] = obs.slots[n:], obs.curvature[n:]
            others, curv = others[: m + n_red], curv[: m + n_red]
            on_red = np.zeros(m + n_red, dtype=bool)
            if m and s.stopping_side_traffic:
                x, y, speed, _, route = fields
                idx = source[:m]
                on_red[:m] = crossing_on_red(self.ctx, x[idx], y[idx], speed[idx], route[idx], lights)
        if obs.zone is not None and self.arrays is not None:
            # the yield wall on every candidate: virtual vehicles kept clear of like real ones
            barrier = yield_barrier(self.ctx, self.arrays, obs.zone.route_index)
            return (
                np.vstack([others, barrier]),
                np.append(curv, np.zeros(len(barrier))),
                np.append(on_red, np.zeros(len(barrier), dtype=bool)),
            )
        return others, curv, on_red

    def _current_observer(self) -> CandidateObserver:
        """The observer of the current candidates (there is one from a :meth:`set_candidates` with paths)."""
        if self.observer is None:
            raise RuntimeError("no candidate paths: the tracker observes after set_candidates with paths")
        return self.observer

    def _id(self, i: int) -> str:
        return self.paths[i].id if 0 <= i < len(self.paths) else ""

    def _segments(self, ego_xy: np.ndarray) -> np.ndarray:
        """Nearest segment (K,) int64 of every candidate: a k-d tree search first, then walked along."""
        if self.segments is None:
            self.segments = np.array([int(p.nearest_segment(ego_xy[None])[0]) for p in self.paths], dtype=np.int64)
        else:  # advance_segment(..., iterations=2, max_step=400) of every path, compiled
            advance_segments(float(ego_xy[0]), float(ego_xy[1]), self.segments, self._current_observer().table, 2, 400)
        return self.segments

    def _path_errors(self, obs: np.ndarray, j: int) -> tuple[float, float]:
        """Lateral error [m] and heading error [rad] of the ego to candidate ``j``, read back from its
        (scaled) observation row."""
        scale, ref = self.ctx.layout.scale, self.ref_index
        return float(obs[j, ref] / scale[ref]), float(obs[j, ref + 1] / scale[ref + 1])

    def _stop_steering(self, obs: np.ndarray, seg: np.ndarray, speed: float) -> float:
        """The path-keeping controlled stop's front-wheel angle [rad]: the pure-pursuit arc back onto
        :attr:`stop_path`, chosen (when a stop begins) as the candidate with the smallest lateral error, not the
        critic's choice, which may be the next lane's path and may switch during the stop."""
        if not 0 <= self.stop_path < len(self.paths):
            self.stop_path = int(np.argmin(np.abs(obs[:, self.ref_index])))
        j = self.stop_path
        curvature = self.curvatures[j]  # segments index the padded table: clip to this path's own points
        return pursuit_steering(
            speed,
            float(curvature[min(int(seg[j]), len(curvature) - 1)]),
            *self._path_errors(obs, j),
            self.ctx.vehicle.wheelbase,
            STOP_LOOKAHEAD_S,
        )

    def step(self, ego: np.ndarray, vehicles: VehicleArrays, lights: Mapping[str, str]) -> Decision:
        """One control cycle. ``ego`` = [p_x, p_y, v_lon, v_lat, phi, omega] (map frame, SI).

        Inputs are read by the rules of :mod:`idc_control.inputs` (a bad field never hides a vehicle); what
        they changed this cycle is in :attr:`Decision.input_events`, and summed in :attr:`input_counts`.
        Wrong types or shapes raise TypeError / ValueError naming the field."""
        t0 = time.perf_counter()
        events: dict[str, int] = {}
        decision = self._step(ego, vehicles, lights, t0, events)
        if events:
            decision.input_events = events
            for key, k in events.items():
                self.input_counts[key] = self.input_counts.get(key, 0) + k
        return decision

    def _step(
        self, ego, vehicles: VehicleArrays, lights: Mapping[str, str], t0: float, events: dict[str, int]
    ) -> Decision:
        raw_ego = np.asarray(ego)
        if raw_ego.dtype.kind not in "biuf":  # strings, objects, complex: not a state, even if they parse
            raise TypeError(f"ego: expected 6 numbers [p_x, p_y, v_lon, v_lat, phi, omega], got {ego!r}")
        ego = raw_ego.astype(float)
        check_vehicles(vehicles)  # wrong types raise whatever the ego state
        lights = clean_lights(lights, events)
        if ego.shape != (6,) or not np.isfinite(ego).all():
            return self.stop(None, f"ego state invalid: {ego.tolist()}", t0)
        if not -math.pi < ego[4] <= math.pi:
            ego[4] = wrap_angle(float(ego[4]))
            events["ego_heading_wrapped"] = 1
        problem = self.envelope_problem(ego)
        if problem is not None:
            return self.stop(None, problem, t0)
        if not self.paths:
            return self.stop(ego, "no candidate paths", t0)
        vehicles = self.memory(
            read_vehicles(
                vehicles,
                float(ego[4]),
                self.settings.max_distance_m,
                len(self.ctx.route_curvature),
                events,
                self.memory.last,
                self.shield.dt,
            ),
            events,
        )
        fields = vehicle_fields(vehicles)
        c = self.settings.constraints
        hit = first_overlap(ego, fields[0], fields[1], fields[3], c.circle_offset_m, c.collision_distance_m)
        if hit >= 0:
            events["overlap"] = 1
            who = vehicles.ids[hit] if len(vehicles.ids) else f"#{hit}"
            return self.stop(ego, f"vehicle {who} overlaps the ego", t0)
        t = {}
        k = len(self.paths)
        seg = self._segments(ego[:2])
        obs = self._current_observer()(ego, fields, lights, seg)
        t["observe_s"] = time.perf_counter() - t0
        values = self.policy.critic_np(obs)
        best = int(np.argmin(values))
        switched = False
        if self.chosen < 0 or self.chosen >= k:
            self.chosen = best
        elif best != self.chosen and values[best] < values[self.chosen] - self.settings.hysteresis:
            self.chosen, switched = best, True
        raw = self.scaling.to_physical(self.policy.actor_np(obs[self.chosen]))
        t["networks_s"] = time.perf_counter() - t0 - t["observe_s"]
        if not (np.isfinite(raw).all() and np.isfinite(values).all()):
            return self.stop(ego, "network output non-finite", t0)
        target, governed = raw, False
        if self.ceilings:  # the governor, where the ego is on the chosen path
            i, wheelbase = int(seg[self.chosen]), self.ctx.vehicle.wheelbase
            path, gov = self.paths[self.chosen], self.settings.governor
            a = governed_acceleration(
                float(raw[1]), float(ego[2]), float(path.s[i]), path.s, self.ceilings[self.chosen], gov
            )
            need = path_steering_need(
                float(ego[2]),
                float(self.curvatures[self.chosen][i]),
                *self._path_errors(obs, self.chosen),
                wheelbase,
                gov,
            )
            delta = governed_steering(float(raw[0]), float(ego[2]), need, wheelbase, gov)
            if a < raw[1] or delta != raw[0]:
                target, governed = np.array([delta, a]), True
        status: Status | Literal["disabled"]
        if self.settings.shield_enabled:
            others, curvature, on_red = self._shield_vehicles(ego, fields, lights)
            others_pred = self.shield.predict_others(others, curvature, self.ctx.scenario, self.shield.prediction_steps)
            rate = self.settings.max_steering_rate_rps * self.shield.dt or None
            path_stop = self.settings.stop_steering == "path"
            stop = self._stop_steering(obs, seg, float(ego[2])) if path_stop else None
            res: ShieldResult = self.shield.solve(
                ego,
                target,
                others_pred,
                delta_hold=float(self.last_command[0]),
                delta_rate=rate,
                delta_stop=stop,
                stop_path=self.stop_paths[self.stop_path] if path_stop else None,
                after_stop=on_red,
            )
            if self.braking and res.status == "corrected" and ego[2] > BRAKE_RELEASE_MPS:
                # a stop in progress goes on until the policy's own action is safe again or the ego stands: a
                # correction that swerves or eases off the brake is checked on a stop it would no longer drive
                res = self.shield.brake(ego, others_pred, stop if stop is not None else float(self.last_command[0]))
            self.braking = res.status == "fallback" or (
                self.braking and res.status != "pass" and ego[2] > BRAKE_RELEASE_MPS
            )
            cmd, status, horizon, u_seq = res.u, res.status, res.horizon, res.u_seq
            if status != "fallback":
                self.stop_path = -1
        else:
            cmd = np.clip(target, self.shield.lo[:2], self.shield.hi[:2])
            u_seq = np.tile(cmd, (self.settings.shield.steps, 1))
            horizon, status = self.shield.rollout(ego, u_seq), "disabled"
        t["shield_s"] = time.perf_counter() - t0 - t["observe_s"] - t["networks_s"]
        cmd = np.clip(cmd, self.shield.lo[:2], self.shield.hi[:2])
        if not np.isfinite(cmd).all():
            return self.stop(ego, "shield output non-finite", t0)
        self.last_command = cmd
        reason = "no command keeps a way to stop: braking at the brake limit" if status == "fallback" else None
        return Decision(
            cmd,
            raw,
            values,
            self.chosen,
            self._id(self.chosen),
            switched,
            status,
            horizon,
            u_seq,
            time.perf_counter() - t0,
            reason,
            t,
            governed,
        )


def safe_sequence(d: Decision, tracker: Tracker) -> np.ndarray:
    """The command sequence (n, 2) [rad, m/s^2] the tracker node publishes for ``d``: finite and inside the
    actuator limits, whatever happened (the replay of a recording compares against the same)."""
    seq = np.asarray(d.command_horizon, dtype=float).reshape(-1, 2)
    seq[0] = d.command
    lo, hi = tracker.shield.lo[:2], tracker.shield.hi[:2]
    bad = ~np.isfinite(seq)
    if bad.any():
        seq[bad] = np.broadcast_to(np.array([0.0, lo[1]]), seq.shape)[bad]
    return np.clip(seq, lo, hi)
