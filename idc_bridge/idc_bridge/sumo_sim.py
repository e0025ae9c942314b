"""SUMO co-simulation around the ego (functional core: no ROS).

:class:`SumoSim` runs the network of :mod:`idc_bridge.sumo_net` with libsumo (in-process, fast; default) or
TraCI (a separate ``sumo``/``sumo-gui`` process, so a user can watch). The ego is a SUMO vehicle of vType
``ego`` that SUMO never drives: it is moved every step with ``moveToXY(keepRoute=2)`` (the exact pose, mapped
onto the nearest lane) and its speed set with ``setSpeed``, with speed and lane-change checks off, so SUMO's
vehicles react to it. See :data:`KEEP_ROUTE` for why not the route-restricted mapping.

Conventions: SUMO reports the front bumper and a navigation angle (degrees, 0 = north, clockwise); the map
frame uses the vehicle centre and a heading (radians CCW from +x, wrapped to (-pi, pi]). :func:`sumo_to_map`
and :func:`map_to_sumo` are the only conversion between the two.

Several egos (the distributed control of :mod:`idc_training.multi_ego`): every ego method takes an
``ego_id`` (default :data:`EGO_ID`, so single-ego callers are unchanged); :meth:`SumoSim.vehicles` for one ego
reports the others at the pose last given to :meth:`~SumoSim.add_ego` / :meth:`~SumoSim.move_ego` (where SUMO
places them in the next step), with their route index, so each ego sees the others like any vehicle.

libsumo is a process-wide singleton: only ONE libsumo :class:`SumoSim` can be open per process. Starting a
second raises :class:`SumoSimError`. Parallel simulations need one process each (e.g. a
``multiprocessing`` pool with the ``spawn`` or ``forkserver`` start method; do not ``fork`` a process that has
a simulation open), or ``backend='traci'``, which allows several instances per process.
"""

from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from idc_control.situation import VehicleArrays, route_curvature
from idc_planning.scenario import CODE_LIGHT, Scenario, wrap_angle

from . import sumo_net

EGO_ID = "ego"
#: moveToXY mode of the ego: bit 1 = exact pose; bit 0 (not set) would restrict the mapping to the ego's own
#: route. With 2 SUMO maps an ego off its connection onto the nearest internal lane; 3 drove the closed loop
#: worse (docs/DESIGN_CHOICES.md).
KEEP_ROUTE = 2

try:  # constants are identical for libsumo and traci
    import traci.constants as tc
except ImportError:  # pragma: no cover - traci ships with the sumo wheels
    tc = None

_LIBSUMO_OWNER: "SumoSim | None" = None

#: SUMO signal characters -> light code (0 red / 1 yellow / 2 green).
SIGNAL_CHAR_CODE = {"G": 2, "g": 2, "O": 2, "y": 1, "Y": 1, "u": 1, "o": 1, "r": 0, "R": 0, "s": 0}


class SumoSimError(RuntimeError):
    """SUMO could not be started or a second libsumo instance was requested."""


# ------------------------------------------------------------------------------------- conversion


def sumo_to_map(x_front, y_front, angle_deg, length):
    """SUMO front bumper + navigation angle [deg, 0 = north, clockwise] -> centre x, y and heading [rad].

    Vectorized: all arguments broadcast (floats or numpy arrays). Heading is wrapped to (-pi, pi].
    """
    heading = wrap_angle(np.pi / 2 - np.radians(angle_deg))
    half = 0.5 * np.asarray(length, dtype=float)
    return x_front - half * np.cos(heading), y_front - half * np.sin(heading), heading


def map_to_sumo(x, y, heading, length):
    """Centre x, y and heading [rad, CCW from +x] -> SUMO front bumper x, y and navigation angle [deg, 0..360)."""
    half = 0.5 * np.asarray(length, dtype=float)
    xf = x + half * np.cos(heading)
    yf = y + half * np.sin(heading)
    angle = np.mod(90.0 - np.degrees(heading), 360.0)
    return xf, yf, angle


# ---------------------------------------------------------------------------------------- geometry


def rectangles_overlap(x0, y0, h0, l0, w0, x, y, h, l, w, tol: float = 1e-9) -> np.ndarray:
    """Separating-axis test of one rectangle (centre x0, y0, heading h0, length l0, width w0) against many.

    Returns a boolean mask over the arrays ``x, y, h, l, w``; touching rectangles (gap <= ``tol``) count as
    overlapping.
    """
    x, y, h, l, w = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (x, y, h, l, w))
    x, y, h, l, w = np.broadcast_arrays(x, y, h, l, w)
    d = np.stack([x - x0, y - y0], axis=-1)  # (n, 2)
    u0 = np.array([math.cos(h0), math.sin(h0)])
    v0 = np.array([-u0[1], u0[0]])
    u1 = np.stack([np.cos(h), np.sin(h)], axis=-1)  # (n, 2)
    v1 = np.stack([-u1[:, 1], u1[:, 0]], axis=-1)
    ok = np.ones(x.shape, dtype=bool)
    for axis in (np.broadcast_to(u0, u1.shape), np.broadcast_to(v0, u1.shape), u1, v1):
        dist = np.abs(np.sum(d * axis, axis=-1))
        r0 = 0.5 * l0 * np.abs(axis @ u0) + 0.5 * w0 * np.abs(axis @ v0)
        r1 = 0.5 * l * np.abs(np.sum(u1 * axis, axis=-1)) + 0.5 * w * np.abs(np.sum(v1 * axis, axis=-1))
        ok &= dist <= r0 + r1 + tol
    return ok


# ------------------------------------------------------------------------------------------ data


@dataclass(frozen=True)
class SimEvent:
    """Something that went wrong or was notable during a step; recorded, never raised."""

    #: teleport | collision | ego_removed | ego_place_failed | ego_add_failed | ego_off_road | subscribe_failed
    #: | step_error
    kind: str
    vehicle_id: str | None
    time: float
    message: str = ""


#: Surrounding vehicles as a struct of arrays: the observation encoder's own type (one definition).
Vehicles = VehicleArrays

#: Events kept in :attr:`SumoSim.events` (older ones are dropped in long runs).
MAX_EVENTS = 10000


class EgoCollisions(NamedTuple):
    indices: np.ndarray  # indices into the Vehicles arrays whose footprint overlaps the ego's
    sumo_collision: bool  # SUMO reported a collision of the ego in the last step
    sumo_teleports: tuple[str, ...]  # vehicles SUMO started teleporting in the last step


@dataclass
class _EgoState:
    route_code: str
    route_index: int
    length: float
    width: float
    present: bool = False  # known to SUMO (added, pending or in the network, and not removed)
    inserted: bool = False  # in the network (departed)
    off_road: bool = False
    pose: tuple[float, float, float, float] | None = None


EGO_WAY_MARGIN_M = 0.3  # ego_in_the_way: lateral margin of a driver's path corridor [m]
PATH_STEP_M = 2.0  # brake_for_ego_path_m: spacing of the ego's poses ahead [m]


def driver_reach(
    speed: np.ndarray, speed_away: np.ndarray | float, decel: float, reaction_s: float, min_gap: float
) -> np.ndarray:
    """How far ahead [m] a driver at ``speed`` [m/s] must start braking (at ``decel`` [m/s^2], after ``reaction_s``
    [s]) to stay ``min_gap`` [m] behind something moving away from it at ``speed_away`` [m/s]."""
    return (
        np.maximum(speed * speed - speed_away * speed_away, 0.0) / (2.0 * decel)
        + np.maximum(speed - speed_away, 0.0) * reaction_s
        + min_gap
    )


def ego_in_the_way(
    pose,
    ego_length: float,
    ego_width: float,
    traffic: Vehicles,
    curvature: np.ndarray,
    decel: float,
    reaction_s: float,
    min_gap: float,
    lookahead_s: float = 0.0,
    reach_m: float | None = None,
) -> np.ndarray:
    """Mask (N,) of the traffic vehicles whose driver must brake for the ego at ``pose`` (x, y, heading, speed):
    the ego's footprint lies ahead of the vehicle within its stopping distance at ``decel`` [m/s^2] plus
    ``reaction_s`` [s] of driving plus ``min_gap`` [m] (relative to the ego's speed away from it), and reaches
    into the vehicle's corridor (its half width + the ego's half extent across its heading +
    :data:`EGO_WAY_MARGIN_M`) around its path, an arc of ``curvature`` (N,) [1/m] (left positive; 0 straight).

    With ``lookahead_s`` > 0 the same holds for the ego's poses straight on at its speed every 0.5 s up to
    ``lookahead_s`` [s], each vehicle's reach lengthened by the distance it drives meanwhile at its speed.
    ``reach_m`` replaces the stopping reach (``math.inf``: anywhere ahead in the corridor)."""
    ex, ey, eh, ev = float(pose[0]), float(pose[1]), float(pose[2]), max(float(pose[3]), 0.0)
    c, s = np.cos(traffic.heading), np.sin(traffic.heading)
    rel = eh - traffic.heading
    along_half = 0.5 * (np.abs(np.cos(rel)) * ego_length + np.abs(np.sin(rel)) * ego_width)
    across_half = 0.5 * (np.abs(np.sin(rel)) * ego_length + np.abs(np.cos(rel)) * ego_width)
    v = np.maximum(traffic.speed, 0.0)
    ve = np.maximum(ev * np.cos(rel), 0.0)  # the ego's speed away from the driver
    reach = driver_reach(v, ve, decel, reaction_s, min_gap) if reach_m is None else reach_m
    corridor = 0.5 * traffic.width + across_half + EGO_WAY_MARGIN_M
    mask = np.zeros(len(traffic.x), dtype=bool)
    for t in np.arange(0.0, lookahead_s + 1e-9, 0.5) if ev > 0.0 else (0.0,):
        dx = ex + ev * t * math.cos(eh) - traffic.x
        dy = ey + ev * t * math.sin(eh) - traffic.y
        lon, lat = c * dx + s * dy, -s * dx + c * dy
        gap = lon - 0.5 * traffic.length - along_half
        off_path = lat - 0.5 * curvature * np.maximum(lon, 0.0) ** 2  # lateral distance from the arc (small angle)
        mask |= (lon > 0.0) & (gap < reach + v * t) & (np.abs(off_path) < corridor)
    return mask


def ego_path_ahead(pose, curvature: float, exit_heading: float, length_m: float, step_m: float = 1.0) -> np.ndarray:
    """Poses (K, 4: x, y, heading, speed 0) every ``step_m`` [m] up to ``length_m`` ahead of an ego at ``pose``
    (x, y, heading [rad], ...) that drives on along its route: turning at ``curvature`` [1/m] (left positive) until
    its heading reaches ``exit_heading`` [rad], then straight on (straight on at once if it is there or past it)."""
    x0, y0, h0 = float(pose[0]), float(pose[1]), float(pose[2])
    s = np.arange(step_m, length_m + 1e-9, step_m)
    turn = math.remainder(exit_heading - h0, 2.0 * math.pi)  # heading change left to the exit [rad]
    s_turn = turn / curvature if curvature != 0.0 and turn * curvature > 0.0 else 0.0
    a = np.minimum(s, s_turn)  # arc length driven on the turn
    h = h0 + curvature * a
    if curvature != 0.0:
        x = x0 + (np.sin(h) - math.sin(h0)) / curvature
        y = y0 - (np.cos(h) - math.cos(h0)) / curvature
    else:
        x, y = x0 + a * math.cos(h0), y0 + a * math.sin(h0)
    straight = s - a
    x, y = x + straight * np.cos(h), y + straight * np.sin(h)
    return np.stack([x, y, h, np.zeros_like(s)], -1)


# ------------------------------------------------------------------------------------------- sim


class SumoSim:
    """A SUMO simulation of a scenario with the ego moved from outside.

    Args:
        scenario: the intersection; the SUMO files are generated or taken from the cache.
        step_length: SUMO step [s].
        seed: SUMO random seed (the run is deterministic for a given seed).
        use_gui: start ``sumo-gui`` (implies ``backend='traci'``).
        backend: ``libsumo`` (in-process, one per process) or ``traci``.
        cache_dir: root of the SUMO file cache (see :func:`idc_bridge.sumo_net.build_network`).
        flow_scale: factor on every traffic flow.
        lane_change_model, depart_speed: passed to :func:`~idc_bridge.sumo_net.build_network`.
        lateral_resolution: enables SUMO's sublane model with this resolution [m] (None: off).
        time_to_teleport: SUMO ``--time-to-teleport`` [s] (negative: never).
        check_junction_collisions: SUMO ``--collision.check-junctions`` (off by default: SUMO's check inside
            the junction reports vehicles on crossing internal lanes that do not touch).
        extra_args: further SUMO command-line arguments.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        step_length: float = 0.1,
        seed: int = 0,
        use_gui: bool = False,
        backend: str = "libsumo",
        cache_dir: str | Path | None = None,
        flow_scale: float = 1.0,
        lane_change_model: str | None = None,
        depart_speed: str | None = None,
        lateral_resolution: float | None = None,
        time_to_teleport: float = 300.0,
        check_junction_collisions: bool = False,
        extra_args: tuple[str, ...] = (),
    ) -> None:
        if backend not in ("libsumo", "traci"):
            raise ValueError(f"backend must be 'libsumo' or 'traci', got {backend!r}")
        if use_gui:
            backend = "traci"
        self.scenario = scenario
        self.step_length = float(step_length)
        self.backend = backend
        self.events: list[SimEvent] = []
        self.files = sumo_net.build_network(
            scenario, cache_dir, flow_scale=flow_scale, lane_change_model=lane_change_model, depart_speed=depart_speed
        )
        self._closed = True
        self._api = None
        self._label = None
        self._meta: dict[str, tuple[int, float, float]] = {}  # vid -> (route index, length, width)
        self._route_index = {code: r.index for code, r in scenario.routes.items()}
        self._egos: dict[str, _EgoState] = {}
        self._vehicles_cache: Vehicles | None = None
        self._colliding: set[str] = set()
        self._teleports: tuple[str, ...] = ()
        self.time = 0.0

        global _LIBSUMO_OWNER
        cmd = self._command(use_gui, seed, lateral_resolution, time_to_teleport, check_junction_collisions, extra_args)
        if backend == "libsumo":
            import libsumo

            if _LIBSUMO_OWNER is not None and _LIBSUMO_OWNER._owner_pid == os.getpid():
                raise SumoSimError(
                    "a libsumo SumoSim is already open in this process (libsumo is a singleton): close it "
                    "first, run each simulation in its own process (multiprocessing 'spawn'), or use "
                    "backend='traci'"
                )
            try:
                if libsumo.simulation.isLoaded():
                    raise SumoSimError(
                        "libsumo already has a simulation loaded in this process (opened outside "
                        "SumoSim or inherited through fork); use a 'spawn' worker process"
                    )
            except AttributeError:  # pragma: no cover - very old libsumo
                pass
            try:
                libsumo.start(cmd)
            except Exception as exc:
                raise SumoSimError(f"libsumo could not start SUMO: {exc}") from exc
            self._api = libsumo
            self._exc = (libsumo.TraCIException,)
            self._owner_pid = os.getpid()
            _LIBSUMO_OWNER = self
        else:
            import traci

            self._label = f"idc-{os.getpid()}-{id(self)}"
            try:
                traci.start(cmd, label=self._label)
            except Exception as exc:
                raise SumoSimError(f"traci could not start SUMO: {exc}") from exc
            self._api = traci.getConnection(self._label)
            self._exc = (traci.exceptions.TraCIException,)
            self._owner_pid = os.getpid()
        self._closed = False
        self._vars = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED)
        self._tls_init()
        self._brake_for_ego = bool(scenario.spec.traffic.vehicle.brake_for_ego)
        self._held: set[str] = set()  # traffic vehicles braking for an ego (their speed set by us)
        self._route_curvature = np.zeros(len(scenario.routes) + 1)  # by route index; the last: unknown route
        self._exit_heading = np.zeros(len(scenario.routes) + 1)
        groups = {}
        for code, r in scenario.routes.items():
            self._route_curvature[r.index] = route_curvature(scenario, code)
            self._exit_heading[r.index] = scenario.lanes[r.exit_lanes[0]].heading
            groups[r.index] = scenario.signal_group_of(r.from_arm, r.movement)
        # [ego route, traffic route]: the traffic's movement is of a crossing phase (see brake_for_ego_path_m)
        self._crossing = np.zeros((len(scenario.routes) + 1,) * 2, dtype=bool)
        for i, gi in groups.items():
            for j, gj in groups.items():
                self._crossing[i, j] = scenario.crossing_phases(gi, gj)
        self._held_for_path: set[str] = set()  # held by brake_for_ego_path_m (they stay eligible in the box)

    # ---------------------------------------------------------------------------------- start/stop

    def _command(
        self, use_gui, seed, lateral_resolution, time_to_teleport, check_junction_collisions, extra_args
    ) -> list[str]:
        import sumolib

        binary = sumolib.checkBinary("sumo-gui" if use_gui else "sumo")
        cmd = [
            binary,
            "-n",
            str(self.files.net),
            "-r",
            str(self.files.routes),
            "-a",
            str(sumo_net.tls_file(self.files, self.scenario, self.step_length)),
            "--step-length",
            f"{self.step_length}",
            "--seed",
            str(int(seed)),
            "--collision.action",
            "warn",
            "--collision.check-junctions",
            "true" if check_junction_collisions else "false",
            "--collision.mingap-factor",
            "0",
            "--time-to-teleport",
            f"{time_to_teleport}",
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--duration-log.disable",
            "true",
            "--xml-validation",
            "never",
        ]
        if lateral_resolution is not None:
            cmd += ["--lateral-resolution", f"{lateral_resolution}"]
        if use_gui:
            cmd += ["--start", "--quit-on-end", "--delay", "100"]
        return cmd + list(extra_args)

    def close(self) -> None:
        """Stop SUMO; idempotent."""
        global _LIBSUMO_OWNER
        if self._closed:
            return
        self._closed = True
        try:
            self._api.close()
        except Exception:  # noqa: BLE001 - closing a dead connection is fine
            pass
        if self.backend == "libsumo" and _LIBSUMO_OWNER is self:
            _LIBSUMO_OWNER = None

    def __enter__(self) -> "SumoSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    def _event(self, kind: str, vid: str | None, message: str = "") -> None:
        self.events.append(SimEvent(kind, vid, self.time, message))
        if len(self.events) > 2 * MAX_EVENTS:  # a long run keeps the newest events only
            del self.events[:MAX_EVENTS]

    # ---------------------------------------------------------------------------------------- step

    def step(self) -> float:
        """Advance one step; returns the simulation time [s]. Never raises for vehicle-level problems."""
        if self._closed:
            raise SumoSimError("simulation is closed")
        api = self._api
        if self._brake_for_ego:
            self._hold_for_egos()
        try:
            api.simulationStep()
        except self._exc as exc:
            self._event("step_error", None, str(exc))
        self.time = api.simulation.getTime()
        self._vehicles_cache = None
        sim = api.simulation
        for vid in sim.getDepartedIDList():
            try:
                if vid in self._egos or vid == EGO_ID:
                    api.vehicle.subscribe(vid, self._vars + (tc.VAR_LANE_ID,))
                    if vid in self._egos:
                        self._egos[vid].present = self._egos[vid].inserted = True
                    continue
                api.vehicle.subscribe(vid, self._vars)
                route = self._route_index.get(api.vehicle.getRouteID(vid), -1)
                self._meta[vid] = (route, api.vehicle.getLength(vid), api.vehicle.getWidth(vid))
            except self._exc as exc:
                self._event("subscribe_failed", vid, str(exc))
        for vid in sim.getArrivedIDList():
            self._meta.pop(vid, None)
        self._teleports = tuple(sim.getStartingTeleportIDList())
        for vid in self._teleports:
            self._event("teleport", vid, "SUMO started a teleport")
        for eid, ego in self._egos.items():
            if not ego.inserted:
                continue
            res = api.vehicle.getSubscriptionResults(eid)
            if not res:  # arrived, removed, or teleporting
                ego.present = ego.inserted = False
                self._event("ego_removed", eid, "SUMO removed the ego; re-added on the next move_ego")
            lane = res.get(tc.VAR_LANE_ID) if res else None
            # on no lane outside the junction box (inside it, a pose between internal lanes is normal)
            off = lane == "" and ego.pose is not None and not bool(self.scenario.in_junction(np.array(ego.pose[:2])))
            if off and not ego.off_road:
                self._event("ego_off_road", eid, f"the ego at {ego.pose} is on no SUMO lane")
            ego.off_road = off
        colliding = sim.getCollidingVehiclesIDList()
        self._colliding = set(colliding)
        for vid in colliding:
            self._event("collision", vid, "SUMO reported a collision")
        return self.time

    def warm_up(self, seconds: float) -> float:
        """Run ``seconds`` of simulation time (e.g. to fill the roads before adding the ego)."""
        end = self.time + seconds - 1e-9
        while self.time < end:
            self.step()
        return self.time

    # ----------------------------------------------------------------------------------------- ego

    def add_ego(
        self,
        x: float,
        y: float,
        heading: float,
        speed: float,
        route_code: str,
        *,
        length: float | None = None,
        width: float | None = None,
        ego_id: str = EGO_ID,
    ) -> bool:
        """Insert the ego (centre x, y [m], heading [rad], speed [m/s]) on ``route_code``; placed on the next step.

        ``ego_id`` names one of several egos (default: the single ego). Returns False (and records an event)
        if SUMO refused it.
        """
        if route_code not in self.scenario.routes:
            raise KeyError(f"unknown route {route_code!r}; expected one of {sorted(self.scenario.routes)}")
        v = self.scenario.spec.traffic.vehicle
        self._egos[ego_id] = _EgoState(
            route_code, self._route_index[route_code], float(length or v.length_m), float(width or v.width_m)
        )
        return self._add_ego(x, y, heading, speed, ego_id)

    def _ego_state(self, ego_id: str) -> _EgoState:
        try:
            return self._egos[ego_id]
        except KeyError:
            raise SumoSimError(f"no ego {ego_id!r}: call add_ego first") from None

    def _add_ego(self, x, y, heading, speed, ego_id) -> bool:
        api, ego = self._api, self._egos[ego_id]
        try:
            if ego_id in api.vehicle.getIDList():
                api.vehicle.unsubscribe(ego_id)
                api.vehicle.remove(ego_id)
        except self._exc:
            pass
        try:
            api.vehicle.add(
                ego_id,
                ego.route_code,
                typeID=sumo_net.EGO_TYPE,
                depart="now",
                departLane="best",
                departPos="base",
                departSpeed=f"{max(0.0, float(speed)):.4f}",
            )
            api.vehicle.setSpeedMode(ego_id, 0)
            api.vehicle.setLaneChangeMode(ego_id, 0)
            api.vehicle.setLength(ego_id, ego.length)
            api.vehicle.setWidth(ego_id, ego.width)
        except self._exc as exc:
            self._event("ego_add_failed", ego_id, str(exc))
            return False
        ego.present, ego.inserted, ego.off_road = True, False, False
        return self._place(x, y, heading, speed, ego_id)

    def move_ego(self, x: float, y: float, heading: float, speed: float, ego_id: str = EGO_ID) -> bool:
        """Move the ego (centre, heading [rad], speed [m/s]) for the next step; re-adds it if SUMO removed it.

        Returns False (and records an event) if SUMO could not place it.
        """
        if not self._ego_state(ego_id).present:
            return self._add_ego(x, y, heading, speed, ego_id)
        return self._place(x, y, heading, speed, ego_id)

    def _place(self, x, y, heading, speed, ego_id) -> bool:
        api, ego = self._api, self._egos[ego_id]
        xf, yf, angle = map_to_sumo(float(x), float(y), float(heading), ego.length)
        try:
            api.vehicle.moveToXY(ego_id, "", -1, float(xf), float(yf), angle=float(angle), keepRoute=KEEP_ROUTE)
            v = max(0.0, float(speed))
            api.vehicle.setSpeed(ego_id, v)
            if ego.inserted:
                api.vehicle.setPreviousSpeed(ego_id, v)  # the speed others see now (moveToXY jumps keep the old)
        except self._exc as exc:
            self._event("ego_place_failed", ego_id, f"moveToXY({x:.2f}, {y:.2f}): {exc}")
            # a vehicle that failed its insertion placement stays pending: remove it, re-add next time
            try:
                if ego_id not in api.vehicle.getIDList():
                    api.vehicle.remove(ego_id)
                    ego.present = ego.inserted = False
            except self._exc:
                ego.present = ego.inserted = False
            return False
        ego.pose = (float(x), float(y), float(heading), float(speed))
        return True

    def remove_ego(self, ego_id: str = EGO_ID) -> None:
        if self._egos.pop(ego_id, None) is None:
            return
        api = self._api
        # Unsubscribe first: a subscription of a removed vehicle makes every later simulationStep fail.
        for call in (api.vehicle.unsubscribe, api.vehicle.remove):
            try:
                call(ego_id)
            except self._exc:
                pass

    def remove_vehicles(self, ids) -> None:
        """Take SUMO vehicles out of the simulation (e.g. where the ego is to be placed); egos are kept
        (:meth:`remove_ego` removes those)."""
        for vid in ids:
            if vid in self._egos:
                continue
            for call in (self._api.vehicle.unsubscribe, self._api.vehicle.remove):
                try:
                    call(vid)
                except self._exc:
                    pass
            self._meta.pop(vid, None)
        self._vehicles_cache = None

    def ego_pose(self, ego_id: str = EGO_ID) -> tuple[float, float, float, float] | None:
        """The ego as SUMO has it now: centre x, y [m], heading [rad], speed [m/s]; None if not in the network."""
        ego = self._egos.get(ego_id)
        if ego is None:
            return None
        r = self._api.vehicle.getSubscriptionResults(ego_id)
        if not r:
            return None
        (xf, yf), ang, spd = r[tc.VAR_POSITION], r[tc.VAR_ANGLE], r[tc.VAR_SPEED]
        x, y, h = sumo_to_map(xf, yf, ang, ego.length)
        return float(x), float(y), float(h), float(spd)

    @property
    def ego_ids(self) -> tuple[str, ...]:
        """The egos added and not removed."""
        return tuple(self._egos)

    # ------------------------------------------------------------------------------------ vehicles

    def _hold_for_egos(self) -> None:
        """Brake the traffic vehicles that have an ego in their way (see ``brake_for_ego``), hand the others
        back to SUMO."""
        held: set[str] = set()
        # inside the junction box only: before and after it the ego is on a lane SUMO knows, and SUMO's own car
        # following (which may brake harder than decel in an emergency) keeps its followers off it
        egos = [
            e
            for e in self._egos.values()
            if e.present and e.pose is not None and bool(self.scenario.in_junction(np.array(e.pose[:2])))
        ]
        traffic = self._traffic() if egos else Vehicles.empty()
        held_for_path: set[str] = set()
        if len(traffic):
            mask = np.zeros(len(traffic), dtype=bool)
            v = self.scenario.spec.traffic.vehicle
            route = np.where(traffic.route >= 0, traffic.route, -1)
            in_box = self.scenario.in_junction(np.stack([traffic.x, traffic.y], -1))
            curv = np.where(in_box, self._route_curvature[route], 0.0)
            args = (traffic, curv, v.decel_mps2, v.tau_s, v.min_gap_m)
            path_mask = np.zeros(len(traffic), dtype=bool)
            waiting = held_before = np.zeros(len(traffic), dtype=bool)  # read only below
            if v.brake_for_ego_path_m > 0.0:
                # before the junction and still able to stop before it, or held for an ego's path already
                reach = driver_reach(np.maximum(traffic.speed, 0.0), 0.0, v.decel_mps2, v.tau_s, v.min_gap_m)
                held_before = np.array([i in self._held_for_path for i in traffic.ids], dtype=bool)
                waiting = (~in_box & (self._gap_to_junction(traffic) < reach)) | held_before
            for e in egos:
                mask |= ego_in_the_way(e.pose, e.length, e.width, *args, v.brake_for_ego_lookahead_s)
                eligible = waiting & self._crossing[e.route_index, route]
                if eligible.any():
                    path_mask |= self._held_for_ego_path(e, eligible, held_before, args)
            held_for_path = {traffic.ids[i] for i in np.flatnonzero(path_mask)}
            held = {traffic.ids[i] for i in np.flatnonzero(mask | path_mask)}
        self._held_for_path = held_for_path
        api = self._api
        for vid in held:
            try:
                api.vehicle.setSpeed(vid, 0.0)  # SUMO brakes towards it at the vehicle's decel
            except self._exc as exc:
                self._event("hold_failed", vid, str(exc))
        for vid in self._held - held:
            try:
                api.vehicle.setSpeed(vid, -1.0)  # SUMO drives it again
            except self._exc:
                pass  # arrived or removed meanwhile
        self._held = held

    def _held_for_ego_path(
        self, ego: _EgoState, eligible: np.ndarray, held_before: np.ndarray, args: tuple
    ) -> np.ndarray:
        """Mask of the ``eligible`` drivers (a crossing phase, before the junction or held already) that wait for
        ``ego``'s path ahead in the junction (``brake_for_ego_path_m``); ``args`` as :func:`ego_in_the_way` takes
        them after the ego's size. One held waits until the ego has left the junction: near the exit its path
        ahead is short, and a car released there drove into it (its turn is not in the corridor's straight line)."""
        v = self.scenario.spec.traffic.vehicle
        out = eligible & held_before
        ahead = ego_path_ahead(
            ego.pose,
            self._route_curvature[ego.route_index],
            self._exit_heading[ego.route_index],
            v.brake_for_ego_path_m,
            PATH_STEP_M,
        )
        for pose in ahead[self.scenario.in_junction(ahead[:, :2])]:
            out |= eligible & ego_in_the_way(pose, ego.length, ego.width, *args, reach_m=math.inf)
        return out

    def _gap_to_junction(self, traffic: Vehicles) -> np.ndarray:
        """Distance [m] from each vehicle's front bumper to the junction box (0 inside it)."""
        j = self.scenario.spec.junction
        fx = traffic.x + 0.5 * traffic.length * np.cos(traffic.heading)
        fy = traffic.y + 0.5 * traffic.length * np.sin(traffic.heading)
        return np.maximum.reduce(
            [np.zeros_like(fx), j.x_range_m[0] - fx, fx - j.x_range_m[1], j.y_range_m[0] - fy, fy - j.y_range_m[1]]
        )

    def vehicles(self, ego_id: str = EGO_ID) -> Vehicles:
        """All vehicles except the ego ``ego_id``, as of the last step: the traffic (cached per step), then the
        other egos at the pose last given to add_ego/move_ego, with their route index."""
        traffic = self._traffic()
        others = [(k, e) for k, e in self._egos.items() if k != ego_id and e.pose is not None]
        if not others:
            return traffic
        rows = np.array([(*e.pose, e.route_index, e.length, e.width) for _, e in others], dtype=float)
        cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
        return Vehicles(
            x=cat(traffic.x, rows[:, 0]),
            y=cat(traffic.y, rows[:, 1]),
            heading=cat(traffic.heading, rows[:, 2]),
            speed=cat(traffic.speed, rows[:, 3]),
            route=cat(traffic.route, rows[:, 4].astype(int)),
            length=cat(traffic.length, rows[:, 5]),
            width=cat(traffic.width, rows[:, 6]),
            ids=[*traffic.ids, *(k for k, _ in others)],
        )

    def _traffic(self) -> Vehicles:
        """The SUMO-driven vehicles as of the last step (cached per step)."""
        if self._vehicles_cache is not None:
            return self._vehicles_cache
        res = self._api.vehicle.getAllSubscriptionResults()
        ids = [k for k in res if k in self._meta]
        if not ids:
            self._vehicles_cache = Vehicles.empty()
            return self._vehicles_cache
        P, A, S = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED
        meta = self._meta
        rows = np.array([(*res[k][P], res[k][A], res[k][S], *meta[k]) for k in ids], dtype=float)
        length = rows[:, 5]
        x, y, h = sumo_to_map(rows[:, 0], rows[:, 1], rows[:, 2], length)
        self._vehicles_cache = Vehicles(
            x=x,
            y=y,
            heading=h,
            speed=rows[:, 3],
            route=rows[:, 4].astype(int),
            length=length,
            width=rows[:, 6].copy(),
            ids=ids,
        )
        return self._vehicles_cache

    def ego_collisions(
        self,
        ego_x: float,
        ego_y: float,
        ego_heading: float,
        ego_length: float,
        ego_width: float,
        vehicles: Vehicles | None = None,
        ego_id: str = EGO_ID,
    ) -> EgoCollisions:
        """Vehicles whose footprint overlaps the ego's rectangle, plus what SUMO reported in the last step."""
        veh = self.vehicles(ego_id) if vehicles is None else vehicles
        if len(veh):
            mask = rectangles_overlap(
                ego_x, ego_y, ego_heading, ego_length, ego_width, veh.x, veh.y, veh.heading, veh.length, veh.width
            )
            idx = np.flatnonzero(mask)
        else:
            idx = np.zeros(0, dtype=int)
        return EgoCollisions(idx, ego_id in self._colliding, self._teleports)

    # ------------------------------------------------------------------------------- traffic light

    def _tls_init(self) -> None:
        api = self._api
        links = api.trafficlight.getControlledLinks(sumo_net.JUNCTION_ID)
        self._group_links: dict[str, list[int]] = {g.id: [] for g in self.scenario.spec.signals.groups}
        for idx, conns in enumerate(links):
            if not conns:
                continue
            in_lane, out_lane, _via = conns[0]
            lk = {"index": idx, "from": in_lane.rpartition("_")[0], "to": out_lane.rpartition("_")[0]}
            _frm, _mov, group = sumo_net.link_movement(self.scenario, lk)
            self._group_links[group].append(idx)
        prog = api.trafficlight.getProgram(sumo_net.JUNCTION_ID)
        logic = next(lg for lg in api.trafficlight.getAllProgramLogics(sumo_net.JUNCTION_ID) if lg.programID == prog)
        self._phases = [(float(p.duration), p.state) for p in logic.phases]

    def _group_code(self, state: str, group: str) -> int:
        idx = self._group_links[group]
        if not idx:
            return -1
        return SIGNAL_CHAR_CODE.get(state[idx[0]], 0)

    def light_states(self) -> dict[str, str]:
        """Signal group id -> red / yellow / green now (what the tracker reads from /idc/traffic_lights)."""
        return light_names(self.traffic_lights())

    def traffic_lights(self) -> dict[str, tuple[int, float]]:
        """Signal group id -> (0 red / 1 yellow / 2 green, seconds to the group's next change; inf if never).

        Read from SUMO's traffic light (state string, phase and next switch) through the link -> group table.
        """
        api = self._api
        tl = sumo_net.JUNCTION_ID
        state = api.trafficlight.getRedYellowGreenState(tl)
        phase = api.trafficlight.getPhase(tl)
        now = api.simulation.getTime()
        # the program leads the plan by one step (sumo_net.tls_file): the state read now changes one step
        # after SUMO's next switch
        remaining = max(0.0, api.trafficlight.getNextSwitch(tl) - now) + self.step_length
        n = len(self._phases)
        out = {}
        for g in self._group_links:
            code = self._group_code(state, g)
            t = remaining
            for k in range(1, n + 1):
                if self._group_code(self._phases[(phase + k) % n][1], g) != code:
                    break
                t += self._phases[(phase + k) % n][0]
            else:
                t = math.inf
            out[g] = (code, t)
        return out

    # ----------------------------------------------------------------------------------------- misc


def light_names(lights: dict[str, tuple[int, float]]) -> dict[str, str]:
    """:meth:`SumoSim.traffic_lights` (group -> (code, seconds to change)) as group -> red / yellow / green."""
    return {g: CODE_LIGHT[int(code)] for g, (code, _) in lights.items()}


def benchmark(sim: SumoSim, steps: int = 200) -> dict[str, float]:
    """Mean wall time per ``step()`` and per ``vehicles()`` [ms] over ``steps`` steps."""
    t_step = t_read = 0.0
    n_veh = 0
    for _ in range(steps):
        t0 = _time.perf_counter()
        sim.step()
        t1 = _time.perf_counter()
        n_veh += len(sim.vehicles())
        t_read += _time.perf_counter() - t1
        t_step += t1 - t0
    return {"step_ms": 1e3 * t_step / steps, "read_ms": 1e3 * t_read / steps, "vehicles": n_veh / steps}
