"""SUMO network, traffic-light program and traffic flows generated from a :class:`Scenario` (functional core).

Everything SUMO needs is derived from the scenario YAML, once, into a cache folder
``<cache>/<name>-<key>/`` where ``key`` hashes the scenario's ``geometry_hash``, its signal plan, its traffic
spec, the generation options and :data:`GENERATOR_VERSION`. The cache root is, in order: the ``cache_dir``
argument, the environment variable ``IDC_CACHE_DIR``, ``<repo>/cache/sumo`` when run from the source tree,
else ``~/.cache/idc/sumo``. A folder is built in a temporary sibling and renamed into place, so worker
processes may build the same scenario at the same time.

Network (netconvert, plain XML, ``--offset.disable-normalization true`` so the SUMO frame == ``map``):

- one node ``C`` at the origin, type ``traffic_light``, with the scenario's junction box as its shape;
  one dead-end node ``<arm>_end`` per arm at the far end of the arm;
- per arm one inbound edge ``<arm>_in`` (ends on the stop line) and one outbound edge ``<arm>_out`` (starts on
  the exit line), both with the arm axis (the median) as their left border (``spreadType="right"``). SUMO lane
  index 0 is the rightmost (kerb) lane, so our lane ``i`` (from the median) of an arm with ``n`` lanes is SUMO
  lane ``n - 1 - i`` (:func:`sumo_lane_index`), SUMO lane id ``<arm>_in_<n-1-i>``;
- explicit connections (:func:`connections`): right turns kerb lane to kerb lane, lefts median lane to median
  lane, straights lane to the laterally matching lane; when a movement has more target lanes than source lanes
  the surplus target lanes are left to the other movements, so no two flows of different arms share a target
  lane on the standard layouts.

Traffic light (``tls.add.xml``, program ``idc``): one static phase per plan phase; a link's state comes from the
signal group of its movement: ``G``/``g`` green, ``y`` yellow, ``r`` red. A green link is ``g`` (yields) when a
foe link (SUMO's own foe matrix from the junction ``request``) of higher rank (straight > right > left) is green
in the same phase: the permissive left turns and the right turns that must yield to crossing traffic. The
program's ``offset`` is chosen so that SUMO's state at simulation time t equals ``scenario.signal_state(t)``.

Routes (``routes.rou.xml``): one route per scenario route, id = route code (``dl``, ...), so a vehicle's route
code is ``vehicle.getRouteID``; one flow per route per entry lane, id ``<code>.<lane>`` (ids carry no meaning
for the consumers); vTypes ``car`` (straight and right) and ``car_left`` from ``scenario.spec.traffic.vehicle``,
differing in their jmIgnoreJunctionFoeProb; vType ``ego`` for the ego vehicle.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from idc_planning.scenario import Scenario
from idc_planning.settings import to_mapping

#: Bump when the generated files change in a way that invalidates old caches.
GENERATOR_VERSION = 6
#: SUMO id of the junction node and of its traffic light.
JUNCTION_ID = "C"
TLS_PROGRAM_ID = "idc"
CAR_TYPE = "car"
EGO_TYPE = "ego"
LEFT_CAR_TYPE = "car_left"  # left-turning traffic (its own jmIgnoreJunctionFoeProb)
#: Lane speed limit [m/s]; vehicles are limited by their vType maxSpeed.
LANE_SPEED_MPS = 13.89
_RANK = {"straight": 2, "right": 1, "left": 0}
_STATE_CHAR = {"red": "r", "yellow": "y"}


class SumoNetError(RuntimeError):
    """netconvert failed or produced a network that does not match the scenario."""


@dataclass(frozen=True)
class SumoFiles:
    """The generated files of one scenario + traffic spec."""

    folder: Path
    net: Path
    routes: Path
    tls: Path
    meta: Path

    def load_meta(self) -> dict:
        return json.loads(self.meta.read_text())


# ------------------------------------------------------------------------------------------ naming


def in_edge(arm: str) -> str:
    return f"{arm}_in"


def out_edge(arm: str) -> str:
    return f"{arm}_out"


def sumo_lane_index(scenario: Scenario, lane_id: str) -> int:
    """SUMO lane index (0 = rightmost/kerb) of a scenario lane (index from the median)."""
    lane = scenario.lanes[lane_id]
    arm = scenario.arms[lane.arm]
    n = len(arm.lanes_in) if lane.inbound else len(arm.lanes_out)
    return n - 1 - lane.index


def sumo_lane_id(scenario: Scenario, lane_id: str) -> str:
    """SUMO lane id (``<edge>_<sumo index>``) of a scenario lane id (``<arm>_in_<i>``)."""
    lane = scenario.lanes[lane_id]
    edge = in_edge(lane.arm) if lane.inbound else out_edge(lane.arm)
    return f"{edge}_{sumo_lane_index(scenario, lane_id)}"


def scenario_lane_id(scenario: Scenario, sumo_lane: str) -> str | None:
    """Inverse of :func:`sumo_lane_id`; None for internal lanes or unknown ids."""
    edge, _, idx = sumo_lane.rpartition("_")
    arm, _, kind = edge.rpartition("_")
    if arm not in scenario.arms or kind not in ("in", "out") or not idx.isdigit():
        return None
    n = len(scenario.arms[arm].lanes_in if kind == "in" else scenario.arms[arm].lanes_out)
    i = n - 1 - int(idx)
    return f"{arm}_{kind}_{i}" if 0 <= i < n else None


def movement_of(scenario: Scenario, from_arm: str, to_arm: str) -> str | None:
    """The movement (left/straight/right) of the scenario route from ``from_arm`` to ``to_arm``, if any."""
    for r in scenario.routes.values():
        if r.from_arm == from_arm and r.to_arm == to_arm:
            return r.movement
    return None


# ------------------------------------------------------------------------------------- connections


def _assign(n_src: int, n_dst: int) -> list[int]:
    """Target position (counted from the turning side) of every source lane (counted from the same side)."""
    return [min(j, n_dst - 1) for j in range(n_src)]


def connections(scenario: Scenario) -> list[tuple[str, str, str]]:
    """All junction connections as (movement, scenario inbound lane id, scenario outbound lane id).

    Right turns: the k-th right-turn lane from the kerb goes to the k-th outbound lane from the kerb. Left
    turns: the k-th left-turn lane from the median to the k-th outbound lane from the median. Straight: to the
    outbound lane with the same index from the median (clipped to the outbound lane count). Extra source lanes
    merge into the last target lane.
    """
    out: list[tuple[str, str, str]] = []
    for arm in scenario.spec.arms:
        for movement in ("left", "straight", "right"):
            src = [i for i, ln in enumerate(arm.lanes_in) if movement in ln.movements]
            if not src:
                continue
            to = scenario.target_arm(arm.id, movement)
            n_dst = len(scenario.arms[to].lanes_out)
            if movement == "right":
                src_k = sorted(src, reverse=True)  # from the kerb
                tgt = [n_dst - 1 - k for k in _assign(len(src_k), n_dst)]
            elif movement == "left":
                src_k = sorted(src)  # from the median
                tgt = _assign(len(src_k), n_dst)
            else:
                src_k = sorted(src)
                tgt = [min(i, n_dst - 1) for i in src_k]
            for i, j in zip(src_k, tgt):
                out.append((movement, f"{arm.id}_in_{i}", f"{to}_out_{j}"))
    return out


# ------------------------------------------------------------------------------------------- cache


def default_cache_root() -> Path:
    env = os.environ.get("IDC_CACHE_DIR")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]
    if (repo / "config" / "scenarios").is_dir():
        return repo / "cache" / "sumo"
    return Path.home() / ".cache" / "idc" / "sumo"


def cache_key(
    scenario: Scenario, *, flow_scale: float = 1.0, lane_change_model: str = "SL2015", depart_speed: str = "max"
) -> str:
    """16 hex chars over geometry hash, signals, traffic, options and generator version."""
    spec = to_mapping(scenario.spec)
    payload = {
        "geometry": scenario.geometry_hash,
        "signals": spec["signals"],
        "traffic": spec["traffic"],
        "flow_scale": float(flow_scale),
        "lane_change_model": lane_change_model,
        "depart_speed": depart_speed,
        "version": GENERATOR_VERSION,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _vehicle_option(scenario: Scenario, name: str, default: str) -> str:
    """Optional spec fields (lane_change_model, depart_speed) if the scenario model has them."""
    for obj in (scenario.spec.traffic.vehicle, scenario.spec.traffic):
        v = getattr(obj, name, None)
        if v is not None:
            return str(v)
    return default


def build_network(
    scenario: Scenario,
    cache_dir: str | Path | None = None,
    *,
    flow_scale: float = 1.0,
    lane_change_model: str | None = None,
    depart_speed: str | None = None,
    force: bool = False,
) -> SumoFiles:
    """Generate (or reuse from the cache) the SUMO files of ``scenario``.

    Args:
        cache_dir: cache root (default :func:`default_cache_root`); the files go to ``<root>/<name>-<key>/``.
        flow_scale: factor on every flow (veh/h).
        lane_change_model: ``LC2013`` or ``SL2015`` (default: the scenario's, else SL2015 as the authors).
        depart_speed: ``max`` or ``desired`` (default: the scenario's, else ``max``).
        force: rebuild even if the cache folder exists.
    """
    lcm = lane_change_model or _vehicle_option(scenario, "lane_change_model", "SL2015")
    dsp = depart_speed or _vehicle_option(scenario, "depart_speed", "max")
    if lcm not in ("LC2013", "SL2015"):
        raise ValueError(f"lane_change_model must be LC2013 or SL2015, got {lcm!r}")
    if dsp not in ("max", "desired"):
        raise ValueError(f"depart_speed must be 'max' or 'desired', got {dsp!r}")
    if flow_scale < 0 or not math.isfinite(flow_scale):
        raise ValueError(f"flow_scale must be finite and >= 0, got {flow_scale}")
    root = Path(cache_dir) if cache_dir is not None else default_cache_root()
    key = cache_key(scenario, flow_scale=flow_scale, lane_change_model=lcm, depart_speed=dsp)
    folder = root / f"{scenario.name}-{key}"
    files = SumoFiles(
        folder, folder / "net.net.xml", folder / "routes.rou.xml", folder / "tls.add.xml", folder / "meta.json"
    )
    if files.meta.exists() and not force:
        return files
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{scenario.name}-{key}-", dir=root))
    try:
        _generate(scenario, tmp, flow_scale=flow_scale, lane_change_model=lcm, depart_speed=dsp, key=key)
        if force and folder.exists():
            shutil.rmtree(folder, ignore_errors=True)
        try:
            os.rename(tmp, folder)
        except OSError:
            if not (folder / "meta.json").exists():  # another process won the race only if it finished
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return files


# -------------------------------------------------------------------------------------- generation


def _fmt(p) -> str:
    return f"{float(p[0]):.4f},{float(p[1]):.4f}"


def _write(tree: ET.Element, path: Path) -> None:
    ET.indent(tree)
    ET.ElementTree(tree).write(path, encoding="UTF-8", xml_declaration=True)


def _netconvert() -> str:
    try:
        import sumolib

        return sumolib.checkBinary("netconvert")
    except Exception:  # noqa: BLE001 - fall back to PATH
        exe = shutil.which("netconvert")
        if exe is None:
            raise SumoNetError("netconvert not found (pip install eclipse-sumo)") from None
        return exe


def _generate(
    scenario: Scenario, d: Path, *, flow_scale: float, lane_change_model: str, depart_speed: str, key: str
) -> None:
    spec = scenario.spec
    # ---- nodes
    nodes = ET.Element("nodes")
    jx, jy = spec.junction.x_range_m, spec.junction.y_range_m
    box = [(jx[0], jy[0]), (jx[1], jy[0]), (jx[1], jy[1]), (jx[0], jy[1])]
    ET.SubElement(
        nodes,
        "node",
        id=JUNCTION_ID,
        x="0.0",
        y="0.0",
        type="traffic_light",
        tl=JUNCTION_ID,
        shape=" ".join(_fmt(p) for p in box),
    )
    for arm in spec.arms:
        u = np.array([math.cos(math.radians(arm.direction_deg)), math.sin(math.radians(arm.direction_deg))])
        far = (arm.stop_line_m + arm.length_m) * u
        ET.SubElement(nodes, "node", id=f"{arm.id}_end", x=f"{far[0]:.4f}", y=f"{far[1]:.4f}", type="dead_end")
    _write(nodes, d / "plain.nod.xml")
    # ---- edges: the arm axis (median) is the left border of both edges
    edges = ET.Element("edges")
    for arm in spec.arms:
        u = np.array([math.cos(math.radians(arm.direction_deg)), math.sin(math.radians(arm.direction_deg))])
        far = (arm.stop_line_m + arm.length_m) * u
        near = arm.stop_line_m * u
        for kind, lanes, a, b, frm, to in (
            ("in", arm.lanes_in, far, near, f"{arm.id}_end", JUNCTION_ID),
            ("out", arm.lanes_out, near, far, JUNCTION_ID, f"{arm.id}_end"),
        ):
            if not lanes:
                continue
            e = ET.SubElement(
                edges,
                "edge",
                id=f"{arm.id}_{kind}",
                attrib={"from": frm, "to": to},
                numLanes=str(len(lanes)),
                speed=f"{LANE_SPEED_MPS}",
                priority="1",
                spreadType="right",
                shape=f"{_fmt(a)} {_fmt(b)}",
            )
            n = len(lanes)
            for i, ln in enumerate(lanes):
                ET.SubElement(e, "lane", index=str(n - 1 - i), width=f"{ln.width_m}")
    _write(edges, d / "plain.edg.xml")
    # ---- connections
    cons = ET.Element("connections")
    for _movement, lin, lout in connections(scenario):
        a, b = scenario.lanes[lin], scenario.lanes[lout]
        ET.SubElement(
            cons,
            "connection",
            attrib={
                "from": in_edge(a.arm),
                "to": out_edge(b.arm),
                "fromLane": str(sumo_lane_index(scenario, lin)),
                "toLane": str(sumo_lane_index(scenario, lout)),
            },
        )
    _write(cons, d / "plain.con.xml")
    cmd = [
        _netconvert(),
        "--node-files",
        str(d / "plain.nod.xml"),
        "--edge-files",
        str(d / "plain.edg.xml"),
        "--connection-files",
        str(d / "plain.con.xml"),
        "--output-file",
        str(d / "net.net.xml"),
        "--offset.disable-normalization",
        "true",
        "--no-turnarounds",
        "true",
        "--tls.guess",
        "false",
        "--tls.default-type",
        "static",
        "--junctions.join",
        "false",
        "--geometry.remove",
        "false",
        "--plain.extend-edge-shape",
        "false",
        "--sidewalks.guess",
        "false",
        "--crossings.guess",
        "false",
        "--walkingareas",
        "false",
        "--no-warnings",
        "true",
        "--xml-validation",
        "never",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not (d / "net.net.xml").exists():
        raise SumoNetError(f"netconvert failed ({res.returncode}): {res.stderr.strip()[-2000:]}")
    links = read_tls_links(d / "net.net.xml")
    _check_links(scenario, links)
    _write_tls(scenario, links, d / "tls.add.xml")
    _write_routes(
        scenario,
        d / "routes.rou.xml",
        flow_scale=flow_scale,
        lane_change_model=lane_change_model,
        depart_speed=depart_speed,
    )
    meta = {
        "scenario": scenario.name,
        "geometry_hash": scenario.geometry_hash,
        "key": key,
        "generator_version": GENERATOR_VERSION,
        "flow_scale": flow_scale,
        "lane_change_model": lane_change_model,
        "depart_speed": depart_speed,
        "junction": JUNCTION_ID,
        "tls_program": TLS_PROGRAM_ID,
        "links": [dict(link) for link in links],
        "routes": {code: r.index for code, r in scenario.routes.items()},
    }
    (d / "meta.json").write_text(json.dumps(meta, indent=1))


def read_tls_links(net_file: Path) -> list[dict]:
    """The traffic-light links of the junction: dicts with index, from/to edge and lane, foes (link indices)."""
    root = ET.parse(net_file).getroot()
    links: dict[int, dict] = {}
    for c in root.iter("connection"):
        if c.get("tl") == JUNCTION_ID:
            idx = int(c.get("linkIndex"))
            links[idx] = {
                "index": idx,
                "from": c.get("from"),
                "fromLane": int(c.get("fromLane")),
                "to": c.get("to"),
                "toLane": int(c.get("toLane")),
                "foes": [],
            }
    for j in root.iter("junction"):
        if j.get("id") != JUNCTION_ID:
            continue
        for req in j.iter("request"):
            idx = int(req.get("index"))
            foes = req.get("foes", "")[::-1]  # rightmost char = link 0
            if idx in links:
                links[idx]["foes"] = [k for k, ch in enumerate(foes) if ch == "1" and k != idx]
    if sorted(links) != list(range(len(links))):
        raise SumoNetError(f"{net_file}: traffic-light link indices are not contiguous: {sorted(links)}")
    return [links[k] for k in sorted(links)]


def link_movement(scenario: Scenario, link: dict) -> tuple[str, str, str]:
    """(from arm, movement, signal group id) of a traffic-light link."""
    frm = link["from"].rpartition("_")[0]
    to = link["to"].rpartition("_")[0]
    movement = movement_of(scenario, frm, to)
    if movement is None:
        raise SumoNetError(f"link {link['index']} {link['from']} -> {link['to']} is no scenario route")
    return frm, movement, scenario.signal_group_of(frm, movement)


def _check_links(scenario: Scenario, links: list[dict]) -> None:
    want = {
        (
            in_edge(scenario.lanes[a].arm),
            sumo_lane_index(scenario, a),
            out_edge(scenario.lanes[b].arm),
            sumo_lane_index(scenario, b),
        )
        for _, a, b in connections(scenario)
    }
    got = {(lk["from"], lk["fromLane"], lk["to"], lk["toLane"]) for lk in links}
    if want != got:
        raise SumoNetError(
            f"netconvert changed the connections: missing {sorted(want - got)}, extra {sorted(got - want)}"
        )


def tls_phases(scenario: Scenario, links: list[dict]) -> list[tuple[float, str]]:
    """(duration [s], SUMO state string) per plan phase."""
    info = [link_movement(scenario, lk) for lk in links]
    phases = []
    for phase in scenario.spec.signals.plan:
        chars = []
        for lk, (_frm, movement, group) in zip(links, info):
            st = phase.states[group]
            if st != "green":
                chars.append(_STATE_CHAR[st])
                continue
            yields = any(
                phase.states[info[f][2]] == "green" and _RANK[info[f][1]] > _RANK[movement] for f in lk["foes"]
            )
            chars.append("g" if yields else "G")
        phases.append((phase.duration_s, "".join(chars)))
    return phases


def _write_tls(scenario: Scenario, links: list[dict], path: Path, lead_s: float = 0.0) -> None:
    cycle = scenario.cycle_s
    # SUMO: cycle time at sim time t is (t - offset) mod cycle; the scenario's is (t + offset_s) mod cycle.
    offset = (-scenario.spec.signals.offset_s - lead_s) % cycle
    root = ET.Element("additional")
    tl = ET.SubElement(root, "tlLogic", id=JUNCTION_ID, type="static", programID=TLS_PROGRAM_ID, offset=f"{offset:.3f}")
    for dur, state in tls_phases(scenario, links):
        ET.SubElement(tl, "phase", duration=f"{dur:.3f}", state=state)
    _write(root, path)


def tls_file(files: SumoFiles, scenario: Scenario, step_length: float) -> Path:
    """The traffic-light program for a simulation with ``step_length`` [s] (written on first use).

    SUMO switches a light at the start of the step that begins at the switch time, so the state read after
    the step that ends at t is the one of t - step_length. This program leads the plan by one step, so the
    state read after the step that ends at t is ``scenario.signal_state(t)``. ``tls.add.xml`` has no lead.
    """
    ms = int(round(step_length * 1000))
    path = files.folder / f"tls-lead{ms}ms.add.xml"
    if not path.exists():
        links = files.load_meta()["links"]
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        _write_tls(scenario, links, tmp, lead_s=ms / 1000.0)
        os.replace(tmp, path)
    return path


def _write_routes(
    scenario: Scenario, path: Path, *, flow_scale: float, lane_change_model: str, depart_speed: str
) -> None:
    v = scenario.spec.traffic.vehicle
    root = ET.Element("routes")
    through_p = v.junction_foe_ignore_prob if v.through_foe_ignore_prob is None else v.through_foe_ignore_prob
    for type_id, p_ignore in ((CAR_TYPE, through_p), (LEFT_CAR_TYPE, v.junction_foe_ignore_prob)):
        ET.SubElement(
            root,
            "vType",
            id=type_id,
            vClass="passenger",
            carFollowModel="Krauss",
            laneChangeModel=lane_change_model,
            sigma=f"{v.sigma}",
            tau=f"{v.tau_s}",
            minGap=f"{v.min_gap_m}",
            accel=f"{v.accel_mps2}",
            decel=f"{v.decel_mps2}",
            maxSpeed=f"{v.max_speed_mps}",
            length=f"{v.length_m}",
            width=f"{v.width_m}",
            jmIgnoreJunctionFoeProb=f"{p_ignore}",
        )
    ET.SubElement(
        root,
        "vType",
        id=EGO_TYPE,
        vClass="passenger",
        carFollowModel="Krauss",
        laneChangeModel=lane_change_model,
        sigma="0",
        maxSpeed="50",
        accel="10",
        decel="10",
        emergencyDecel="12",
        length=f"{v.length_m}",
        width=f"{v.width_m}",
        color="1,0,0",
    )
    for code, r in scenario.routes.items():
        ET.SubElement(root, "route", id=code, edges=f"{in_edge(r.from_arm)} {out_edge(r.to_arm)}")
    flows = []
    for code, r in scenario.routes.items():
        vph = scenario.spec.traffic.route_overrides.get(code, scenario.spec.traffic.veh_per_hour_per_lane)
        vph *= flow_scale
        if vph <= 0:
            continue
        for lane_id in r.entry_lanes:
            flows.append((code, lane_id, vph))
    for code, lane_id, vph in flows:
        kind = LEFT_CAR_TYPE if scenario.routes[code].movement == "left" else CAR_TYPE
        rate = (
            {"vehsPerHour": f"{vph:.4f}"}
            if scenario.spec.traffic.arrivals == "regular"
            else {"period": f"exp({vph / 3600.0:.6f})"}
        )
        flow = ET.SubElement(
            root,
            "flow",
            id=f"{code}.{scenario.lanes[lane_id].index}",
            type=kind,
            route=code,
            begin="0",
            end="1e7",
            **rate,
            departLane=str(sumo_lane_index(scenario, lane_id)),
            departSpeed=depart_speed,
            departPos="base",
        )
        if kind == CAR_TYPE and v.through_ignores_left_turners:
            # a vehicle parameter (SUMO reads it per vehicle, not per vType): the flow passes it to each vehicle
            ET.SubElement(flow, "param", key="junctionModel.ignoreTypes", value=LEFT_CAR_TYPE)
    _write(root, path)


# ------------------------------------------------------------------------------------ verification


def lane_shapes(net_file: Path) -> dict[str, np.ndarray]:
    """SUMO lane id -> shape (k, 2) of the non-internal lanes of a generated network."""
    root = ET.parse(net_file).getroot()
    out = {}
    for e in root.iter("edge"):
        if e.get("function") == "internal":
            continue
        for ln in e.iter("lane"):
            out[ln.get("id")] = np.array([[float(c) for c in p.split(",")[:2]] for p in ln.get("shape").split()])
    return out
