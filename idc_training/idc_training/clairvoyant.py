"""The clairvoyant bound of an episode: the earliest time the ego could have passed, knowing the traffic.

For an episode's start state, the earliest step at which the ego's centre could be ``passed_after_m`` beyond its
exit line (what :class:`~idc_control.outcome.EpisodeJudge` calls passed, so the bound compares with the episode's
``time_to_pass_s`` step for step), driving along one of the task's candidate paths

* within the ego's limits: accelerations in [a_min, a_max] of :class:`~idc_control.vehicle.VehicleParams`, the
  stack's speed limit (:attr:`ConstraintSettings.speed_limit_mps`) and, in curves, the lateral acceleration of the
  planner's and the governor's curve limit (sqrt(a_lat / |curvature|));
* lawfully: never crossing the stop line while the ego's light is red (the judge's red wall), nor at yellow if it
  could still stop before the line braking at ``yellow_decel_mps2`` when the yellow began (the stack's wall at
  yellow, :func:`~idc_control.right_of_way.red_wall_active`; an ego that could not stop then may go), and, for a task
  that gives way (``yield_to``), out of the priority route's conflict strip from ``yield_gap_s`` before each
  priority vehicle reaches it until it has left it (the yield wall's rule, with the arrival times known);
* without relying on anybody reacting to it: the other vehicles drive as they did in the episode's traffic
  *without the ego* (:func:`record_traffic` replays the episode's SUMO seed, start and warm-up with the ego taken
  out), and the ego keeps the judge's collision distance from each of them at every step. Exempt, as the
  shield exempts them, are vehicles behind the ego in its lane and heading its way (keeping clear of the car
  ahead is the follower's duty), and the vehicles of the ego's own route that start behind it.

The search is exact on a lattice (:class:`Lattice`): the ego model's own discrete step (x_{k+1} = x_k + dt v_k,
v_{k+1} = v_k + dt a_k, kept >= 0), accelerations in multiples of a_max / ``accel_levels``, so speeds are multiples
of dv = dt a_max / levels and positions multiples of dt dv: every lattice state is reached exactly. The
reachable set of (speed, position) cells is carried forward step by step as bit words (a breadth-first dynamic
program over passing each vehicle before or after it, all at once; during yellow the cells held at its onset are
a second set), and the first step with a reachable cell past the line is the bound. The vehicles' occupancy of
the path is a boolean (step, position) grid, from the collision distance between the ego's two circles at each
path point and every vehicle's two circles.

The start lateral offset and heading error (< 0.5 m, 0.1 rad) are left out: the ego is on the path. Between
candidate paths the bound takes the fastest; a change between them on the way is not searched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import numba as nb
import numpy as np

from idc_control.constraints import ConstraintSettings
from idc_control.lateral_governor import GovernorSettings
from idc_control.outcome import EpisodeJudge
from idc_control.situation import FOLLOWER_CONE_RAD, FOLLOWER_LATERAL_M, EncoderSettings, TaskContext
from idc_control.right_of_way import yield_zones
from idc_planning.path import Path
from idc_planning.planner import curve_speed_limit
from idc_planning.settings import setting

DT = 0.1  # control period and SUMO step [s]
OCCUPANCY_STEP_M = 0.1  # spacing of the path points the occupancy is computed at [m]


@dataclass(frozen=True)
class ClairvoyantSettings:
    """The ego's limits for the bound (defaults: the stack's)."""

    speed_limit_mps: float = setting(
        ConstraintSettings().speed_limit_mps, gt=0.0, le=30.0, doc="highest speed [m/s]: the stack's speed limit"
    )
    lateral_accel_mps2: float = setting(
        GovernorSettings().lateral_accel_mps2,
        ge=0.0,
        le=10.0,
        doc="in curves the speed is at most sqrt(this / |curvature|) [m/s^2]: the planner's and the governor's "
        "curve limit; 0 = no curve limit (the ego model's linear tyres have none)",
    )
    accel_levels: int = setting(
        1,
        ge=1,
        le=4,
        doc="accelerations are multiples of a_max / this (the lattice's "
        "resolution: speeds in steps of dt a_max / this)",
    )
    yellow_decel_mps2: float = setting(
        EncoderSettings().yellow_decel_mps2,
        ge=0.0,
        le=10.0,
        doc="at yellow the stop line holds an ego that can still stop before it braking at this [m/s^2], as the "
        "stack's wall does; 0 = only red holds it (the judge counts only entering at red)",
    )


@dataclass(frozen=True)
class Lattice:
    """Cells of the (speed, position) lattice: row ``j`` is speed ``j dv`` [m/s], column ``c`` arc length
    ``s0 + c ds`` [m] with ``ds = dt dv``; an acceleration moves ``up`` rows up at most, ``down`` rows down."""

    s0: float
    dv: float
    n_rows: int
    n_cells: int
    up: int
    down: int
    dt: float = DT

    @property
    def ds(self) -> float:
        return self.dt * self.dv

    @classmethod
    def build(
        cls, s0: float, s_end: float, a_min: float, a_max: float, settings: ClairvoyantSettings, dt: float = DT
    ) -> "Lattice":
        """A lattice from arc length ``s0`` to beyond ``s_end`` [m] for accelerations [``a_min``, ``a_max``]
        [m/s^2]; a_min rounds towards 0 to a multiple of the acceleration step (never a stronger brake)."""
        if not (a_max > 0.0 > a_min):
            raise ValueError(f"clairvoyant bound: need a_min < 0 < a_max, got {a_min}, {a_max}")
        if not s_end > s0:
            raise ValueError(
                f"clairvoyant bound: the line to pass (s = {s_end:.2f} m) must lie ahead of the start (s = {s0:.2f} m)"
            )
        step = a_max / settings.accel_levels
        dv = dt * step
        rows = int(math.floor(settings.speed_limit_mps / dv + 1e-9)) + 1
        cells = int(math.ceil((s_end - s0) / (dt * dv))) + rows + 1  # one step beyond s_end at any speed
        return cls(float(s0), dv, rows, cells, settings.accel_levels, int(math.floor(-a_min / step + 1e-9)), dt)

    def s(self) -> np.ndarray:
        """Arc length of every column [m]."""
        return self.s0 + self.ds * np.arange(self.n_cells)

    def v(self) -> np.ndarray:
        """Speed of every row [m/s]."""
        return self.dv * np.arange(self.n_rows)

    def cell(self, s: float) -> int:
        """The last column at or before arc length ``s`` [m]."""
        return int(math.floor((s - self.s0) / self.ds + 1e-9))

    def row(self, v: float) -> int:
        """The nearest row to speed ``v`` [m/s] (clamped to the lattice)."""
        return int(np.clip(round(max(v, 0.0) / self.dv), 0, self.n_rows - 1))


@dataclass(frozen=True)
class FastestPass:
    """The result of :func:`fastest_pass`: ``steps`` (None: not within the grid's steps) and, if asked for, the
    profile that achieves it: arc length [m] and speed [m/s] at steps 0..steps."""

    steps: int | None
    s: np.ndarray | None = None
    v: np.ndarray | None = None

    @property
    def time_s(self) -> float | None:
        return None if self.steps is None else self.steps * DT


#: the ego's light as the search reads it; a light state that is none of these holds the ego as red does
LIGHT_CODE = {"green": 0, "yellow": 1, "red": 2}


def light_codes(lights) -> np.ndarray:
    """Light states (names, or booleans: red) as int8 :data:`LIGHT_CODE`."""
    a = np.asarray(lights)
    if a.dtype == bool:
        return (a * 2).astype(np.int8)
    if a.dtype.kind in "iu":
        return a.astype(np.int8)
    return np.array([LIGHT_CODE.get(str(x), 2) for x in a], dtype=np.int8)


def pack(cells: np.ndarray) -> np.ndarray:
    """Boolean cells (..., C) as bit words (..., ceil(C / 64)) uint64: cell c is bit c % 64 of word c // 64."""
    b = np.packbits(np.asarray(cells, dtype=bool), axis=-1, bitorder="little")
    pad = (-b.shape[-1]) % 8
    if pad:
        b = np.concatenate([b, np.zeros(b.shape[:-1] + (pad,), np.uint8)], -1)
    return np.ascontiguousarray(b).view(np.uint64)


def unpack(words: np.ndarray, n_cells: int) -> np.ndarray:
    """The inverse of :func:`pack`."""
    return np.unpackbits(np.ascontiguousarray(words).view(np.uint8), axis=-1, count=n_cells, bitorder="little").astype(
        bool
    )


@nb.njit(cache=True)
def _carry(src, dst, moved, free, speed_ok, up, down, wall, hold):
    """One step of the ego model for the cells ``src`` (J, W) into ``dst``: row j moves j cells (x += dt v), then
    up to ``up`` rows up or ``down`` rows down (braking below 0 stops the car: rows 1..down reach row 0); kept
    where ``free`` (W,) and ``speed_ok`` (J, W) allow. ``hold``: no step from ``wall`` or before it to beyond it."""
    J, W = src.shape
    full = np.uint64(0xFFFFFFFFFFFFFFFF)
    for j in range(J):
        q, r = j >> 6, j & 63
        for w in range(W - 1, -1, -1):
            lo = w - q
            val = np.uint64(0)
            if lo >= 0:
                val = src[j, lo] << np.uint64(r) if r else src[j, lo]
                if r and lo >= 1:
                    val |= src[j, lo - 1] >> np.uint64(64 - r)
            moved[j, w] = val
        if hold and wall >= 0:
            for c in range(wall + 1, min(wall + 1 + j, W * 64)):
                moved[j, c >> 6] &= full ^ (np.uint64(1) << np.uint64(c & 63))
    for j in range(J):
        for w in range(W):
            val = moved[j, w]
            for d in range(1, up + 1):
                if j - d >= 0:
                    val |= moved[j - d, w]
            for d in range(1, down + 1):
                if j + d < J:
                    val |= moved[j + d, w]
            dst[j, w] = val & free[w] & speed_ok[j, w]


@nb.njit(cache=True)
def _hold_stoppable(reach, held, wall, yellow_src):
    """Yellow begins: move the cells from which the ego can still stop before the line (per row j, cells up to
    ``yellow_src[j]``, and not past ``wall``) from ``reach`` to ``held``."""
    J, W = reach.shape
    for j in range(J):
        lim = min(wall, yellow_src[j])
        if lim < 0:
            continue
        for w in range(min(lim >> 6, W - 1) + 1):
            b = lim - w * 64
            mask = np.uint64(0xFFFFFFFFFFFFFFFF) if b >= 63 else (np.uint64(1) << np.uint64(b + 1)) - np.uint64(1)
            held[j, w] |= reach[j, w] & mask
            reach[j, w] &= ~mask


@nb.njit(cache=True)
def _advance(reach, held, free, light, prev, wall, yellow_src, speed_ok, pass_cell, up, down, hist_reach, hist_held):
    """Carry the reachable cells over the steps of ``free`` (n, W) (the cells free at the next n steps).

    ``reach`` (J, W): the cells free to cross the stop line (``wall``: the last cell before it, -1: none) unless the
    light is red; ``held`` (J, W): the cells that could still stop when the light turned yellow, which may not
    cross it until green. ``light`` (n,): the ego's light before each step (:data:`LIGHT_CODE`), ``prev`` the one
    before the first; ``yellow_src`` (J,): per row, the last cell from which the ego can still stop before the line.
    Returns the steps done until a cell beyond ``pass_cell`` was reached (-1: not within them; -2: nothing
    reachable any more). ``hist_reach``, ``hist_held`` (n or 0, J, W): the sets after each step."""
    J, W = reach.shape
    moved = np.zeros_like(reach)
    nxt = np.zeros_like(reach)
    for i in range(free.shape[0]):
        light_i = light[i]
        if light_i == 1 and prev != 1:
            if wall >= 0:
                _hold_stoppable(reach, held, wall, yellow_src)
        elif light_i != 1:
            for j in range(J):
                for w in range(W):
                    reach[j, w] |= held[j, w]
                    held[j, w] = 0
        prev = light_i
        _carry(reach, nxt, moved, free[i], speed_ok, up, down, wall, light_i == 2)
        reach[:] = nxt
        alive = False
        for j in range(J):
            for w in range(W):
                if held[j, w]:
                    alive = True
        if alive:
            _carry(held, nxt, moved, free[i], speed_ok, up, down, wall, True)
            held[:] = nxt
        alive = False
        passed = False
        for j in range(J):
            for w in range(W):
                val = reach[j, w]
                if val or held[j, w]:
                    alive = True
                if val and w * 64 + 63 > pass_cell:
                    first = pass_cell + 1 - w * 64
                    if first <= 0 or (val >> np.uint64(first)) != 0:
                        passed = True
        if hist_reach.shape[0]:
            hist_reach[i] = reach
            hist_held[i] = held
        if passed:
            return i + 1
        if not alive:
            return -2
    return -1


class PassSearch:
    """:func:`fastest_pass` step by step: ``advance`` over the next steps' free cells as they become known."""

    def __init__(
        self,
        lattice: Lattice,
        start_row: int,
        wall_cell: int | None,
        pass_cell: int,
        speed_ok: np.ndarray | None = None,
        profile: bool = False,
        yellow_decel_mps2: float = 0.0,
    ) -> None:
        J, C = lattice.n_rows, lattice.n_cells
        if not 0 <= start_row < J:
            raise ValueError(f"fastest_pass: start row {start_row} outside the lattice's 0..{J - 1}")
        self.lattice, self.wall, self.pass_cell = lattice, -1 if wall_cell is None else int(wall_cell), pass_cell
        # per row, the last cell from which its speed still stops with the front at the line (0.5 m before the wall)
        if yellow_decel_mps2 > 0.0 and wall_cell is not None:
            stop = lattice.v() ** 2 / (2.0 * yellow_decel_mps2) + 0.5
            self.yellow_src = np.floor(self.wall - stop / lattice.ds + 1e-9).astype(np.int64)
        else:
            self.yellow_src = np.full(J, -(10**9), dtype=np.int64)  # yellow holds nobody
        start = np.zeros((J, C), dtype=bool)
        start[start_row, 0] = True
        self.reach = pack(start)
        self.held = np.zeros_like(self.reach)
        self.speed_ok = pack(np.ones((J, C), bool) if speed_ok is None else speed_ok)
        self.steps = 0  # steps carried so far
        self.result: int | None = None  # the pass step, once found
        self.dead = False
        self.prev = 0  # the light before step 0 counts as green: a start at yellow is its onset
        self.history = [(self.reach.copy()[None], self.held.copy()[None])] if profile else None
        self.light: list[int] = []

    @property
    def done(self) -> bool:
        return self.result is not None or self.dead

    def advance(self, free: np.ndarray, light: np.ndarray) -> None:
        """Carry on over ``len(free)`` steps: ``free`` (n, n_cells) at steps steps + 1 .., ``light`` (n,) at steps
        steps .. (the light before each step: names, :data:`LIGHT_CODE`, or True for red)."""
        if self.done or not len(free):
            return
        if free.shape[1] != self.lattice.n_cells:
            raise ValueError(f"fastest_pass: free has {free.shape[1]} columns, the lattice {self.lattice.n_cells}")
        J, W = self.reach.shape
        n_hist = len(free) if self.history is not None else 0
        hist = np.zeros((n_hist, J, W), np.uint64), np.zeros((n_hist, J, W), np.uint64)
        light = light_codes(light)[: len(free)]
        if len(light) < len(free):
            raise ValueError(f"fastest_pass: {len(free)} steps but the light of {len(light)}")
        done = _advance(
            self.reach,
            self.held,
            pack(free),
            light,
            self.prev,
            self.wall,
            self.yellow_src,
            self.speed_ok,
            self.pass_cell,
            self.lattice.up,
            self.lattice.down,
            *hist,
        )
        n = len(free) if done < 0 else done
        self.prev = int(light[n - 1])
        if self.history is not None:
            self.history.append((hist[0][:n], hist[1][:n]))
            self.light.extend(int(x) for x in light[:n])
        self.steps += n
        if done > 0:
            self.result = self.steps
        elif done == -2:
            self.dead = True

    def outcome(self) -> FastestPass:
        if self.result is None:
            return FastestPass(None)
        if self.history is None:
            return FastestPass(self.result)
        return _backtrack(
            self, np.concatenate([h[0] for h in self.history]), np.concatenate([h[1] for h in self.history])
        )


def fastest_pass(
    lattice: Lattice,
    start_row: int,
    free: np.ndarray,
    red: np.ndarray,
    wall_cell: int | None,
    pass_cell: int,
    speed_ok: np.ndarray | None = None,
    profile: bool = False,
    yellow_decel_mps2: float = 0.0,
) -> FastestPass:
    """Earliest step at which a cell beyond column ``pass_cell`` is reachable from (``start_row``, column 0).

    ``free`` (K + 1, n_cells): where the ego's centre may be at each step 0..K (step 0 is not checked, as the
    judge does not check it); ``red`` (>= K,): whether the ego's light is red at each step (or its
    :data:`LIGHT_CODE`), which forbids the step from a column <= ``wall_cell`` to one beyond it (None: no stop
    line ahead), at yellow from where it could stop at ``yellow_decel_mps2`` (0: never); ``speed_ok`` (n_rows,
    n_cells): the speeds allowed at each position (None: all). ``profile``: also return a fastest profile.
    """
    if free.shape[1] != lattice.n_cells:
        raise ValueError(f"fastest_pass: free has {free.shape[1]} columns, the lattice {lattice.n_cells}")
    search = PassSearch(lattice, start_row, wall_cell, pass_cell, speed_ok, profile, yellow_decel_mps2)
    search.advance(free[1:], light_codes(red)[: len(free) - 1])
    return search.outcome()


def _backtrack(search: PassSearch, reach: np.ndarray, held: np.ndarray) -> FastestPass:
    """A profile through the kept reachable sets ``reach``, ``held`` (steps + 1, J, W) of ``search`` that ends past
    its pass cell at its pass step: from the last cell back, a predecessor at every step under the same rules."""
    lat, C, wall, steps = search.lattice, search.lattice.n_cells, search.wall, search.result
    light = np.array(search.light)
    stoppable = np.arange(C)[None, :] <= np.minimum(wall, search.yellow_src)[:, None]
    last = unpack(reach[steps], C)
    rows, cols = np.nonzero(last[:, search.pass_cell + 1 :])
    j, c, layer = int(rows[0]), int(cols[0]) + search.pass_cell + 1, "reach"
    path = [(j, c)]
    for k in range(steps - 1, -1, -1):
        a, h = unpack(reach[k], C), unpack(held[k], C)
        before = light[k - 1] if k else 0
        if light[k] == 1 and before != 1 and wall >= 0:  # yellow begins: the stoppable cells are held
            a, h = a & ~stoppable, h | (a & stoppable)
        elif light[k] != 1:
            a, h = a | h, np.zeros_like(h)
        src, hold = (a, light[k] == 2) if layer == "reach" else (h, True)
        found = None
        lo, hi = (0, lat.down) if j == 0 else (max(j - lat.up, 0), min(j + lat.down, lat.n_rows - 1))
        for jp in range(lo, hi + 1):
            cp = c - jp
            if cp < 0 or not src[jp, cp] or (hold and wall >= 0 and cp <= wall < c):
                continue
            found = (jp, cp)
            break
        if found is None:  # cannot happen: every kept cell has a predecessor
            raise RuntimeError(f"clairvoyant profile: no predecessor of row {j}, column {c} at step {k + 1}")
        j, c = found
        layer = "reach" if unpack(reach[k], C)[j, c] else "held"
        path.append(found)
    path.reverse()
    rows_, cols_ = np.array(path).T
    return FastestPass(steps, lat.s0 + lat.ds * cols_, lat.dv * rows_)


# --------------------------------------------------------------------------------------------- recorded traffic


class Rows(NamedTuple):
    """Vehicles over a range of steps, one row per vehicle and step."""

    step: np.ndarray  # (M,) int
    vehicle: np.ndarray  # (M,) int, a number per vehicle id
    x: np.ndarray  # (M,) centre [m]
    y: np.ndarray  # (M,)
    heading: np.ndarray  # (M,) [rad]
    route: np.ndarray  # (M,) int scenario route index, -1 unknown


class TrafficRecord:
    """The vehicles and the ego's light at steps 0, 1, ... of 0.1 s. ``more``: a function that returns the next
    step's (vehicles, light), called only as far as :meth:`upto` asks and at most up to step ``limit``: a replay
    steps its SUMO no further than the search needs."""

    def __init__(
        self,
        steps: Sequence = (),
        lights: Sequence[str] = (),
        more: Callable[[], tuple] | None = None,
        limit: int | None = None,
    ) -> None:
        if len(steps) != len(lights):
            raise ValueError(f"TrafficRecord: {len(steps)} vehicle steps but {len(lights)} light states")
        self._cols: list[list[np.ndarray]] = [[], [], [], [], []]  # vehicle number, x, y, heading, route
        self._number: dict[str, int] = {}
        self.lights: list[str] = []
        self._more, self.limit = more, limit
        for veh, light in zip(steps, lights):
            self.append(veh, light)

    @classmethod
    def from_steps(cls, steps: Sequence, lights: Sequence[str]) -> "TrafficRecord":
        """From per-step vehicles (anything with ``x``, ``y``, ``heading``, ``route`` and ``ids``, such as
        :class:`~idc_control.situation.VehicleArrays`) and the ego's light per step."""
        return cls(steps, lights)

    def append(self, veh, light: str) -> None:
        """Record the next step."""
        n = len(veh.x)
        ids = list(veh.ids) if len(veh.ids) == n else [f"#{len(self.lights)}.{i}" for i in range(n)]
        self._cols[0].append(np.array([self._number.setdefault(i, len(self._number)) for i in ids], dtype=int))
        for c, a, kind in zip(self._cols[1:], (veh.x, veh.y, veh.heading, veh.route), (float, float, float, int)):
            c.append(np.asarray(a, dtype=kind).reshape(n))
        self.lights.append(str(light))

    @property
    def n_steps(self) -> int:
        """Steps recorded so far (K + 1 for steps 0..K)."""
        return len(self.lights)

    @property
    def n_vehicles(self) -> int:
        return len(self._number)

    def upto(self, k: int) -> int:
        """Record up to step ``k`` where the record can grow; returns the last step recorded (<= k)."""
        while self.n_steps <= k and self._more is not None and (self.limit is None or self.n_steps <= self.limit):
            self.append(*self._more())
        return min(k, self.n_steps - 1)

    def rows(self, k0: int, k1: int) -> Rows:
        """The vehicles at steps ``k0`` .. ``k1`` (as far as recorded)."""
        k0, k1 = max(k0, 0), min(k1, self.n_steps - 1)
        if k1 < k0:
            z = np.zeros(0)
            return Rows(z.astype(int), z.astype(int), z, z, z, z.astype(int))
        step = np.concatenate([np.full(len(self._cols[0][k]), k) for k in range(k0, k1 + 1)])
        return Rows(step.astype(int), *(np.concatenate(c[k0 : k1 + 1]) for c in self._cols))

    def light_codes(self, k0: int, k1: int) -> np.ndarray:
        """The ego's light at steps ``k0`` .. ``k1`` as :data:`LIGHT_CODE`."""
        return light_codes(self.lights[k0 : k1 + 1])


def record_traffic(env, steps: int) -> TrafficRecord:
    """The traffic of the episode ``env`` was just reset for, without the ego: the ego is taken out of SUMO at
    once; the record steps the traffic on as far as asked, up to ``steps`` steps, with the ego's light."""
    group = env.ctx.signal_group
    env.end_episode()

    def read() -> tuple:
        return env.sim.vehicles(), env.sim.light_states().get(group, "red")

    def more() -> tuple:
        env.sim.step()
        return read()

    vehicles, light = read()
    return TrafficRecord([vehicles], [light], more, steps)


# ----------------------------------------------------------------------------------------------------- the bound

CHUNK_STEPS = 50  # the search reads the traffic this many steps at a time


class PathBound:
    """The search for the fastest lawful pass along one candidate path (:func:`path_bound`), fed the traffic
    chunk by chunk (:meth:`advance`)."""

    def __init__(
        self,
        ctx: TaskContext,
        path: Path,
        ego0: np.ndarray,
        settings: ClairvoyantSettings = ClairvoyantSettings(),
        profile: bool = False,
        constraints: ConstraintSettings = ConstraintSettings(),
    ) -> None:
        from scipy.spatial import cKDTree

        self.ctx, self.path, self.constraints = ctx, path, constraints
        judge = EpisodeJudge(ctx, constraints)
        ego0 = np.asarray(ego0, dtype=float)
        if ego0.shape != (6,) or not np.isfinite(ego0).all():
            raise ValueError(f"clairvoyant bound: the start state must be 6 finite numbers, got {ego0!r}")
        self.s_start = float(path.arc_length(ego0[:2][None])[0])
        along_exit = path.xy @ judge.exit_dir - judge.exit_stop - judge.passed_after_m
        beyond = np.flatnonzero(along_exit > 0.0)
        if not len(beyond):
            raise ValueError(
                f"clairvoyant bound: path {path.id!r} ends before the line {judge.passed_after_m} m past its exit line"
            )
        i = slice(max(beyond[0] - 1, 0), beyond[0] + 1)
        self.s_pass = float(np.interp(0.0, along_exit[i], path.s[i]))
        lat = self.lattice = Lattice.build(self.s_start, self.s_pass, ctx.vehicle.a_min, ctx.vehicle.a_max, settings)
        s_cells = lat.s()
        # the occupancy is computed at points every OCCUPANCY_STEP_M; a lattice cell reads its nearest point
        self.s_occ = np.arange(self.s_start, s_cells[-1] + OCCUPANCY_STEP_M, OCCUPANCY_STEP_M)
        self.xy, self.heading, _ = path.at_arc_length(self.s_occ)
        self.u = np.stack([np.cos(self.heading), np.sin(self.heading)], -1)
        off = constraints.circle_offset_m
        self.tree = cKDTree(np.concatenate([self.xy + off * self.u, self.xy - off * self.u]))
        reach = constraints.collision_distance_m + 2.0 * off
        self.box = (self.xy.min(0) - reach, self.xy.max(0) + reach)
        self.nearest = np.clip(np.rint((s_cells - self.s_start) / OCCUPANCY_STEP_M).astype(int), 0, len(self.s_occ) - 1)
        self.strips = [
            (z, (s_cells >= z.s_in) & (s_cells <= z.s_out))
            for z in (yield_zones(ctx, path.arrays) if ctx.spec.yield_to else [])
        ]
        self.lead = int(round(ctx.settings.yield_gap_s / DT)) if self.strips else 0
        entry = ctx.entry_lane
        s_stop = float(np.dot(entry.end - path.xy[0], entry.direction))
        s_wall = s_stop - 0.5 * ctx.vehicle.length + 0.5  # the judge's red wall: the front may be 0.5 m past
        speed_ok = None
        if settings.lateral_accel_mps2 > 0.0:
            limit = np.interp(s_cells, path.s, curve_speed_limit(path.curvature, settings.lateral_accel_mps2))
            speed_ok = lat.v()[:, None] <= limit[None, :] + 1e-9
        self.search = PassSearch(
            lat,
            lat.row(float(ego0[2])),
            lat.cell(s_wall) if s_wall >= self.s_start else None,
            lat.cell(self.s_pass),
            speed_ok,
            profile,
            settings.yellow_decel_mps2,
        )
        self.seen = np.zeros(0, dtype=bool)  # per vehicle number: first recorded already
        self.ignored = np.zeros(0, dtype=bool)  # per vehicle number: a follower of the own route

    def advance(self, traffic: TrafficRecord, k1: int) -> None:
        """Carry the search on to step ``k1`` (the traffic recorded that far, and ``yield_gap_s`` beyond where it
        gives way)."""
        k0 = self.search.steps
        if self.search.done or k1 <= k0:
            return
        rows = traffic.rows(k0, k1 + self.lead)
        self._note_followers(rows, traffic.n_vehicles)
        now = (rows.step > k0) & (rows.step <= k1)
        free = ~self._blocked(Rows(*(a[now] for a in rows)), k0, k1)[:, self.nearest]
        s = self.ctx.settings
        for z, strip in self.strips:
            prio = rows.route == z.route_index
            along = (rows.x[prio] - z.origin[0]) * z.direction[0] + (rows.y[prio] - z.origin[1]) * z.direction[1]
            occupied = np.zeros(k1 + self.lead + 1 - k0, dtype=bool)
            occupied[rows.step[prio][np.abs(along - z.cross_along) <= s.yield_clearance_m] - k0] = True
            closed = occupied.copy()
            for d in range(1, self.lead + 1):  # out of the strip yield_gap_s before a priority vehicle is in it
                closed[:-d] |= occupied[d:]
            free[np.ix_(closed[1 : k1 - k0 + 1], strip)] = False
        self.search.advance(free, traffic.light_codes(k0, k1 - 1))

    def _note_followers(self, rows: Rows, n_vehicles: int) -> None:
        """Vehicles of the ego's own route behind its start when first recorded: its followers, which never pass it
        (one lane per movement), so the traffic without the ego, where they drive through its place, says nothing
        about the ego's way."""
        grow = n_vehicles - len(self.seen)
        if grow > 0:
            self.seen = np.concatenate([self.seen, np.zeros(grow, bool)])
            self.ignored = np.concatenate([self.ignored, np.zeros(grow, bool)])
        new = ~self.seen[rows.vehicle]
        if not new.any():
            return
        veh, idx = np.unique(rows.vehicle[new], return_index=True)  # rows are in step order: first = earliest
        first = np.flatnonzero(new)[idx]
        self.seen[veh] = True
        own = rows.route[first] == self.ctx.route.index
        if own.any():
            s_first = self.path.arc_length(np.stack([rows.x[first[own]], rows.y[first[own]]], -1))
            self.ignored[veh[own][s_first < self.s_start]] = True

    def _blocked(self, rows: Rows, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, P) at steps k0 + 1 .. k1: an ego on the path at each occupancy point (with the path's heading)
        would be within ``collision_distance_m`` of a vehicle (circle centres), unless that vehicle is behind it in
        its lane heading its way (a follower: keeping clear is its duty) or an ignored follower of the own route."""
        from scipy.spatial import cKDTree

        blocked = np.zeros((k1 - k0, len(self.s_occ)), dtype=bool)
        lo, hi = self.box
        keep = (
            ~self.ignored[rows.vehicle] & (rows.x >= lo[0]) & (rows.x <= hi[0]) & (rows.y >= lo[1]) & (rows.y <= hi[1])
        )
        if not keep.any():
            return blocked
        step, vh = rows.step[keep] - k0 - 1, rows.heading[keep]
        centre = np.stack([rows.x[keep], rows.y[keep]], -1)
        vu = np.stack([np.cos(vh), np.sin(vh)], -1)
        off, n = self.constraints.circle_offset_m, len(self.s_occ)
        for sign in (1.0, -1.0):  # each vehicle circle against every ego circle within the collision distance
            pairs = cKDTree(centre + sign * off * vu).sparse_distance_matrix(
                self.tree, self.constraints.collision_distance_m, output_type="ndarray"
            )
            if not len(pairs):
                continue
            row, point = pairs["i"].astype(int), pairs["j"].astype(int) % n
            dx, dy = centre[row, 0] - self.xy[point, 0], centre[row, 1] - self.xy[point, 1]
            u = self.u[point]
            lon, lat = dx * u[:, 0] + dy * u[:, 1], -dx * u[:, 1] + dy * u[:, 0]
            follower = (
                (lon < 0.0)
                & (np.abs(lat) < FOLLOWER_LATERAL_M)
                & (np.cos(vh[row] - self.heading[point]) > math.cos(FOLLOWER_CONE_RAD))
            )
            blocked[step[row[~follower]], point[~follower]] = True
        return blocked


def search_bounds(searches: Sequence[PathBound], traffic: TrafficRecord) -> None:
    """Run the path searches side by side over the traffic, chunk by chunk, until one passes (the others then
    cannot pass earlier: each ran the whole chunk), all are stuck, or the traffic ends."""
    lead = max((s.lead for s in searches), default=0)
    k = 0
    while True:
        active = [s for s in searches if not s.search.done]
        if not active:
            return
        k1 = min(k + CHUNK_STEPS, traffic.upto(k + CHUNK_STEPS + lead))
        if k1 <= k:
            return
        for s in active:
            s.advance(traffic, k1)
        k = k1
        if any(s.search.result is not None for s in searches):
            return


def path_bound(
    ctx: TaskContext,
    path: Path,
    ego0: np.ndarray,
    traffic: TrafficRecord,
    settings: ClairvoyantSettings = ClairvoyantSettings(),
    profile: bool = False,
    constraints: ConstraintSettings = ConstraintSettings(),
) -> FastestPass:
    """The fastest lawful pass along ``path`` from the start state ``ego0`` (6,) through ``traffic``."""
    search = PathBound(ctx, path, ego0, settings, profile, constraints)
    search_bounds([search], traffic)
    return search.search.outcome()


def episode_bound(
    ctx: TaskContext,
    paths: Sequence[Path],
    ego0: np.ndarray,
    traffic: TrafficRecord,
    settings: ClairvoyantSettings = ClairvoyantSettings(),
) -> dict:
    """The bound over the task's candidate ``paths``: ``clairvoyant_s`` (the earliest time to pass [s], None if
    no path passes within the recorded steps) and ``clairvoyant_path`` (the index of the path that gives it)."""
    searches = [PathBound(ctx, p, ego0, settings) for p in paths]
    search_bounds(searches, traffic)
    done = [(s.search.result, i) for i, s in enumerate(searches) if s.search.result is not None]
    best = min(done) if done else None
    return {
        "clairvoyant_s": None if best is None else round(best[0] * DT, 6),
        "clairvoyant_path": None if best is None else best[1],
    }
