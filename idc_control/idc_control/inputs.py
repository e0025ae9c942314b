"""Input hygiene of the tracker core: what :meth:`~idc_control.tracker.Tracker.step` accepts, and how it reads
a bad field.

The rules, each counted by the tracker (:attr:`~idc_control.tracker.Tracker.input_counts`):

* Wrong types or shapes are refused with one clear error (:class:`TypeError` / :class:`ValueError` naming the
  field): an array of strings, fields of different lengths, a non-mapping light table.
* A vehicle whose position is known is never dropped. A non-finite or absurd speed (beyond ``MAX_SPEED_MPS``)
  is estimated from the track's motion since the last cycle where the same id was seen (``speed_from_track``),
  else it makes a standing vehicle at its position (``bad_speed`` counts both); a non-finite heading is the
  direction of that motion where the track moved, else the ego's heading, so that it reads as a standing
  leader where it is (``bad_heading``); a heading outside (-pi, pi] is wrapped (``heading_wrapped``); an unknown
  route index reads as "unknown" (-1, ``bad_route``).
* A vehicle without a finite position cannot be placed: it is left out and counted (``no_position``); one
  beyond ``max_distance`` [m] of the junction is out of every check's reach and left out (``far_away``).
* A light value other than red, yellow or green reads as red (``unknown_light``).

The fast path (every field valid) allocates nothing and returns the caller's arrays.
"""

from __future__ import annotations

import math
from typing import Mapping

import numba as nb
import numpy as np

from idc_planning.scenario import wrap_angle

from .situation import VehicleArrays, vehicle_fields

MAX_SPEED_MPS = 100.0  # speeds beyond this [m/s] are not a measurement
LIGHT_VALUES = frozenset(("red", "yellow", "green"))
_NUMERIC = "biuf"  # numpy dtype kinds accepted for numeric fields


def _numeric(name: str, a) -> np.ndarray:
    """``a`` as a 1-D numeric array, or a TypeError / ValueError naming the field."""
    arr = np.asarray(a)
    if arr.dtype.kind not in _NUMERIC:
        raise TypeError(f"vehicles.{name}: expected numbers, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise ValueError(f"vehicles.{name}: expected a 1-D array, got shape {arr.shape}")
    return arr


def check_vehicles(v: VehicleArrays) -> None:
    """Refuse ``v`` if it is not a :class:`VehicleArrays` of 1-D numeric fields of one length."""
    if not isinstance(v, VehicleArrays):
        raise TypeError(f"vehicles: expected VehicleArrays, got {type(v).__name__}")
    n = len(_numeric("x", v.x))
    for name in ("y", "heading", "speed", "route"):
        if len(_numeric(name, getattr(v, name))) != n:
            raise ValueError(f"vehicles.{name}: {len(getattr(v, name))} values, vehicles.x has {n}")
    for name in ("length", "width"):
        a = getattr(v, name)
        if a is not None and len(_numeric(name, a)) != n:
            raise ValueError(f"vehicles.{name}: {len(a)} values, vehicles.x has {n}")
    if len(v.ids) not in (0, n):
        raise ValueError(f"vehicles.ids: {len(v.ids)} ids, vehicles.x has {n}")


def clean_vehicles(
    v: VehicleArrays,
    ego_heading: float,
    max_distance: float,
    n_routes: int,
    counts: dict[str, int],
    last: VehicleArrays | None = None,
    dt: float = 0.1,
) -> VehicleArrays:
    """``v`` (already :func:`check_vehicles`-ed) read by the rules of this module; ``counts`` gains one per
    vehicle and rule that applied. ``last``: the previous cycle's vehicles (with ids), ``dt`` [s] before, from
    which a bad speed or heading is estimated. Returns new arrays (the caller's are not changed)."""
    x, y = np.asarray(v.x, float), np.asarray(v.y, float)
    heading, speed = np.array(v.heading, float), np.array(v.speed, float)
    route = np.asarray(v.route)
    with np.errstate(invalid="ignore"):
        placed = np.isfinite(x) & np.isfinite(y)
        near = placed & (np.abs(x) <= max_distance) & (np.abs(y) <= max_distance)
        bad_speed = near & ~(np.abs(speed) <= MAX_SPEED_MPS)
        bad_heading = near & ~np.isfinite(heading)
        wrapped = near & np.isfinite(heading) & ((heading <= -math.pi) | (heading > math.pi))
        route_f = route.astype(float)
        bad_route = near & ~(
            np.isfinite(route_f) & (route_f >= -1) & (route_f < n_routes) & (route_f == np.round(route_f))
        )
    for key, mask in (
        ("no_position", ~placed),
        ("far_away", placed & ~near),
        ("bad_speed", bad_speed),
        ("bad_heading", bad_heading),
        ("heading_wrapped", wrapped),
        ("bad_route", bad_route),
    ):
        k = int(mask.sum())
        if k:
            counts[key] = counts.get(key, 0) + k
    speed[bad_speed] = 0.0
    est_heading = np.full(len(x), np.nan)
    if last is not None and len(last.ids) and len(v.ids) and (bad_speed | bad_heading).any():
        _from_track(v, last, dt, x, y, heading, speed, bad_speed, bad_heading, est_heading, counts)
    heading[bad_heading] = np.where(np.isfinite(est_heading[bad_heading]), est_heading[bad_heading], ego_heading)
    heading[wrapped] = wrap_angle(heading[wrapped])
    route_i = np.where(bad_route, -1.0, np.nan_to_num(route_f, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
    pick = lambda a: None if a is None else np.asarray(a)[near]  # noqa: E731
    ids = [i for i, k in zip(v.ids, near) if k] if len(v.ids) else ()
    return VehicleArrays(
        x[near], y[near], heading[near], speed[near], route_i[near], pick(v.length), pick(v.width), ids
    )


@nb.njit(cache=True)
def all_valid(x, y, speed, heading, route, n_routes, max_distance):
    """Whether every vehicle is as the rules of this module want it: finite, within ``max_distance`` [m] of the
    origin, below its speed limit, heading in (-pi, pi], route in [-1, ``n_routes``) (the allocation-free fast
    path; where it fails, :func:`clean_vehicles` reads the fields)."""
    for i in range(x.shape[0]):
        if not (math.isfinite(x[i]) and math.isfinite(y[i]) and math.isfinite(heading[i]) and math.isfinite(speed[i])):
            return False
        if abs(x[i]) > max_distance or abs(y[i]) > max_distance or abs(speed[i]) > MAX_SPEED_MPS:
            return False
        if heading[i] <= -math.pi or heading[i] > math.pi or route[i] < -1 or route[i] >= n_routes:
            return False
    return True


#: a track that moved less than this [m] since the last cycle gives no heading estimate
MIN_TRACK_MOTION_M = 0.05


def _from_track(
    v: VehicleArrays,
    last: VehicleArrays,
    dt: float,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    bad_speed: np.ndarray,
    bad_heading: np.ndarray,
    est_heading: np.ndarray,
    counts: dict[str, int],
) -> None:
    """Fill, in place, the bad speeds (``speed``) and the heading estimates (``est_heading``) of the vehicles
    flagged ``bad_speed`` / ``bad_heading`` whose id ``last`` holds: from the motion between the two cycles
    (only the flagged rows are looked at: a bad field is rare)."""
    where = {vid: j for j, vid in enumerate(last.ids)}
    lx, ly = np.asarray(last.x, float), np.asarray(last.y, float)
    for i in np.flatnonzero(bad_speed | bad_heading):
        j = where.get(v.ids[i])
        if j is None:
            continue
        dx, dy = x[i] - lx[j], y[i] - ly[j]
        moved = math.hypot(dx, dy)
        h = math.atan2(dy, dx) if moved >= MIN_TRACK_MOTION_M else math.nan
        if bad_heading[i]:
            est_heading[i] = h
        if bad_speed[i]:
            along = heading[i] if math.isfinite(heading[i]) and not bad_heading[i] else h
            if math.isfinite(along):
                speed[i] = min(max((dx * math.cos(along) + dy * math.sin(along)) / dt, 0.0), MAX_SPEED_MPS)
                counts["speed_from_track"] = counts.get("speed_from_track", 0) + 1


def clean_lights(lights: Mapping[str, str], counts: dict[str, int]) -> Mapping[str, str]:
    """``lights`` with every value other than red / yellow / green read as red (counted ``unknown_light``);
    the caller's mapping itself where all are known. A non-mapping is a TypeError."""
    if not isinstance(lights, Mapping):
        raise TypeError(f"lights: expected a mapping of signal group -> red/yellow/green, got {type(lights).__name__}")
    bad = [k for k, val in lights.items() if not (isinstance(val, str) and val in LIGHT_VALUES)]
    if not bad:
        return lights
    counts["unknown_light"] = counts.get("unknown_light", 0) + len(bad)
    return {k: ("red" if k in bad else val) for k, val in lights.items()}


def read_vehicles(
    v: VehicleArrays,
    ego_heading: float,
    max_distance: float,
    n_routes: int,
    counts: dict[str, int] | None = None,
    last: VehicleArrays | None = None,
    dt: float = 0.1,
) -> VehicleArrays:
    """``v`` checked (:func:`check_vehicles`) and read by the rules of this module: ``v`` itself where every
    field is valid, else :func:`clean_vehicles` of it (``last``, ``dt``: the previous cycle's vehicles, for
    estimating bad speeds and headings from the tracks' motion)."""
    check_vehicles(v)
    if all_valid(*vehicle_fields(v), n_routes, float(max_distance)):
        return v
    return clean_vehicles(v, ego_heading, max_distance, n_routes, {} if counts is None else counts, last, dt)


class TrackMemory:
    """Vehicles that vanish from the input are kept for ``hold_s`` [s], moved on at their last speed and heading
    (counted ``held``): a detection dropped for a cycle or two does not hide a vehicle from the shield. Works
    on the tracks' ids; without ids nothing is held."""

    def __init__(self, hold_s: float, dt: float) -> None:
        self.hold_cycles = int(round(hold_s / dt))
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self._last: VehicleArrays | None = None  # last cycle's vehicles, held ones included
        self._age = np.zeros(0, dtype=np.int64)  # cycles since each of them was seen

    @property
    def last(self) -> VehicleArrays | None:
        """The last cycle's vehicles (held ones included), or None before the first cycle."""
        return self._last

    def __call__(self, v: VehicleArrays, counts: dict[str, int]) -> VehicleArrays:
        """``v`` with the held vehicles appended (``v`` itself where none is held)."""
        last, self._last = self._last, v
        age_last, self._age = self._age, np.zeros(len(v), dtype=np.int64)
        if self.hold_cycles <= 0 or last is None or not len(last.ids) or not len(last) or (len(v) and not len(v.ids)):
            return v  # nothing to hold, or tracks without ids to match
        seen = set(v.ids)
        keep = np.array([i not in seen for i in last.ids]) & (age_last < self.hold_cycles)
        if not keep.any():
            return v
        k = np.flatnonzero(keep)
        step = self.dt * np.maximum(np.asarray(last.speed, float)[k], 0.0)
        h = np.asarray(last.heading, float)[k]
        counts["held"] = counts.get("held", 0) + len(k)
        size = [
            None if a is None or b is None else np.concatenate([np.asarray(a, float), np.asarray(b, float)[k]])
            for a, b in ((v.length, last.length), (v.width, last.width))
        ]
        merged = VehicleArrays(
            np.concatenate([np.asarray(v.x, float), np.asarray(last.x, float)[k] + step * np.cos(h)]),
            np.concatenate([np.asarray(v.y, float), np.asarray(last.y, float)[k] + step * np.sin(h)]),
            np.concatenate([np.asarray(v.heading, float), h]),
            np.concatenate([np.asarray(v.speed, float), np.asarray(last.speed, float)[k]]),
            np.concatenate([np.asarray(v.route), np.asarray(last.route)[k]]).astype(np.int64),
            size[0],
            size[1],
            list(v.ids) + [last.ids[i] for i in k],
        )
        self._last, self._age = merged, np.concatenate([self._age, age_last[k] + 1])
        return merged
