"""What the ``viz`` node draws, built from plain arrays (functional core: message types only, no rclpy).

The stack's own topics carry what the controller needs (``idc_control.msgs``): vehicles as a PointCloud2 of
float64 fields without z, the ego as odometry, the lights as a JointState of signal groups. RViz and Foxglove
draw none of them as objects. This module turns them into what they can draw, all in the ``map`` frame:

* vehicles and the ego as boxes of their length, width and heading with a text label (route, speed);
* every signal-controlled movement as a bar across its lane on the stop line, coloured by its light, and per
  approach one lamp per signal group beside the road with a label (group, state, seconds to the change);
* the vehicles as a PointCloud2 with float32 x, y, z and the speed as intensity;
* the ego as a PoseStamped, as odometry, and as the transform ``map`` -> ``base_link``.

Each marker array starts with a DELETEALL, so a vehicle that left leaves no box behind (one topic per kind,
so that clearing one kind keeps the others). Inputs that cannot be drawn are skipped, not guessed: a vehicle
without a finite position, an ego state with a non-finite pose. Colours are RGBA in 0..1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from geometry_msgs.msg import PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from idc_control.msgs import encode_ego_state
from idc_control.situation import VehicleArrays
from idc_planning.path_msgs import FRAME_ID, yaw_to_quaternion
from idc_planning.qos import SENSOR_DATA, TopicQos
from idc_planning.scenario import Scenario
from idc_planning.settings import setting

# Topics the viz node publishes (relative: they follow the node's namespace), and /tf.
VEHICLE_MARKERS = "idc/viz/vehicles"
EGO_MARKERS = "idc/viz/ego"
LIGHT_MARKERS = "idc/viz/lights"
VEHICLE_POINTS = "idc/viz/vehicle_points"
EGO_POSE = "idc/viz/ego_pose"
EGO_ODOM = "idc/viz/ego_odom"
TF_TOPIC = "/tf"
PUBLISHED = {
    VEHICLE_MARKERS: MarkerArray,
    EGO_MARKERS: MarkerArray,
    LIGHT_MARKERS: MarkerArray,
    VEHICLE_POINTS: PointCloud2,
    EGO_POSE: PoseStamped,
    EGO_ODOM: Odometry,
}
#: What other nodes publish for RViz already (planner: candidates, tracker: chosen path and shield horizon).
FROM_THE_STACK = {
    "idc/candidate_paths/markers": MarkerArray,
    "idc/tracker/markers": MarkerArray,
    "idc/selected_path": PathMsg,
}
#: Every topic the shipped RViz and Foxglove layouts draw.
SHOWN = {**PUBLISHED, **FROM_THE_STACK}

LIGHT_RGBA = {"red": (0.9, 0.1, 0.1, 1.0), "yellow": (1.0, 0.8, 0.0, 1.0), "green": (0.1, 0.8, 0.1, 1.0)}
UNKNOWN_RGBA = (0.5, 0.5, 0.5, 1.0)  # a signal group the last lights message did not carry
VEHICLE_RGBA = (0.55, 0.6, 0.7, 0.9)
EGO_RGBA = (0.1, 0.45, 0.95, 1.0)
LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class VizInputQos:
    """The viz node's subscriptions (``qos.<topic>.*``): best effort, so that it matches reliable and sensor-data
    publishers and never holds one back; a viewer draws the newest state."""

    ego_state: TopicQos = setting(SENSOR_DATA, doc="idc/ego_state (nav_msgs/Odometry)")
    surrounding_vehicles: TopicQos = setting(SENSOR_DATA, doc="idc/surrounding_vehicles (sensor_msgs/PointCloud2)")
    traffic_lights: TopicQos = setting(SENSOR_DATA, doc="idc/traffic_lights (sensor_msgs/JointState)")


@dataclass(frozen=True)
class FoxgloveSettings:
    """The Foxglove WebSocket server of the viz node (``foxglove-sdk``): a live view without a ROS bridge."""

    enabled: bool = setting(
        False,
        doc="serve every drawn topic (and the stack's commands, lights, diagnostics) "
        "to the Foxglove app over WebSocket",
    )
    host: str = setting(
        "127.0.0.1", doc="address the server binds to; 127.0.0.1 keeps it on this host, 0.0.0.0 serves every interface"
    )
    port: int = setting(8765, ge=0, le=65535, doc="TCP port; 0 takes a free one (logged at start)")
    latched_repeat_s: float = setting(
        1.0,
        gt=0.0,
        le=60.0,
        doc="latched topics (candidate paths, engage state) "
        "are sent again this often, so that an app that "
        "connects later shows them [s]",
    )


@dataclass(frozen=True)
class VizSettings:
    """Sizes, frames and labels of what the viz node draws."""

    ego_length_m: float = setting(4.8, gt=0.0, le=30.0, doc="length of the ego's box [m]")
    ego_width_m: float = setting(2.0, gt=0.0, le=5.0, doc="width of the ego's box [m]")
    default_length_m: float = setting(
        4.8, gt=0.0, le=30.0, doc="length of a vehicle whose length is missing or not positive [m]"
    )
    default_width_m: float = setting(
        2.0, gt=0.0, le=5.0, doc="width of a vehicle whose width is missing or not positive [m]"
    )
    box_height_m: float = setting(1.5, gt=0.0, le=5.0, doc="height of the vehicle and ego boxes [m]")
    labels: bool = setting(True, doc="text labels over vehicles, ego and lamps")
    label_size_m: float = setting(1.2, gt=0.0, le=10.0, doc="text height of the labels [m]")
    lamp_height_m: float = setting(3.0, gt=0.0, le=20.0, doc="height of the lowest lamp of an approach [m]")
    lamp_size_m: float = setting(1.0, gt=0.0, le=5.0, doc="diameter of a lamp [m]")
    lamp_offset_m: float = setting(
        1.5, ge=0.0, le=20.0, doc="lamps stand this far right of an approach's outermost inbound lane [m]"
    )
    base_frame: str = setting("base_link", doc="child frame of the ego's transform and odometry")
    max_rate_hz: float = setting(
        20.0,
        ge=0.0,
        le=1000.0,
        doc="each input is drawn at most this often, by the wall clock (a simulation "
        "faster than real time sends more than a viewer shows); 0: every message [Hz]",
    )
    foxglove: FoxgloveSettings = setting(FoxgloveSettings())


def _color(rgba: Sequence[float]) -> ColorRGBA:
    return ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def _marker(kind: int, ns: int | str, index: int, stamp, frame: str = FRAME_ID) -> Marker:
    m = Marker()
    m.header.frame_id = frame
    if stamp is not None:
        m.header.stamp = stamp
    m.ns, m.id, m.type, m.action = str(ns), int(index), kind, Marker.ADD
    m.pose.orientation.w = 1.0
    return m


def clear_all(stamp=None) -> Marker:
    """A DELETEALL marker: drops what the topic drew before."""
    m = _marker(Marker.CUBE, "", 0, stamp)
    m.action = Marker.DELETEALL
    return m


def box_markers(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    height: float,
    rgba: Sequence[float],
    ns: str,
    stamp=None,
) -> list[Marker]:
    """One CUBE per entry: centre (x, y) [m] at half the height above the ground, yaw ``heading`` [rad], size
    length x width x height [m]."""
    qz, qw = yaw_to_quaternion(np.asarray(heading, dtype=float))
    color = _color(rgba)
    out = []
    for i in range(len(x)):
        m = _marker(Marker.CUBE, ns, i, stamp)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = float(x[i]), float(y[i]), 0.5 * height
        m.pose.orientation.z, m.pose.orientation.w = float(qz[i]), float(qw[i])
        m.scale.x, m.scale.y, m.scale.z = float(length[i]), float(width[i]), float(height)
        m.color = color
        out.append(m)
    return out


def label_markers(
    x: np.ndarray,
    y: np.ndarray,
    z: float | np.ndarray,
    texts: Sequence[str],
    size: float,
    ns: str,
    stamp=None,
    rgba: Sequence[float] = LABEL_RGBA,
) -> list[Marker]:
    """One TEXT_VIEW_FACING per entry at (x, y, z) [m], ``size`` [m] high."""
    z = np.broadcast_to(np.asarray(z, dtype=float), (len(x),))
    color = _color(rgba)
    out = []
    for i, text in enumerate(texts):
        m = _marker(Marker.TEXT_VIEW_FACING, ns, i, stamp)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = float(x[i]), float(y[i]), float(z[i])
        m.scale.z = float(size)
        m.color = color
        m.text = text
        out.append(m)
    return out


def drawable_vehicles(v: VehicleArrays, s: VizSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask of vehicles with a finite position, their lengths, their widths) [m]; a missing, non-finite or
    non-positive size is drawn at the default size, a non-finite heading as 0."""
    n = len(v.x)
    ok = np.isfinite(np.asarray(v.x, dtype=float)) & np.isfinite(np.asarray(v.y, dtype=float))

    def size(values, default):
        a = np.full(n, default) if values is None or len(values) != n else np.asarray(values, dtype=float)
        return np.where(np.isfinite(a) & (a > 0.0), a, default)

    return ok, size(v.length, s.default_length_m), size(v.width, s.default_width_m)


def vehicle_markers(v: VehicleArrays, route_codes: Mapping[int, str], s: VizSettings, stamp=None) -> MarkerArray:
    """Boxes (namespace ``vehicles``) and, with ``s.labels``, labels ``<route code> <speed> m/s`` (namespace
    ``vehicle_labels``; ``?`` for an unknown route) of the vehicles with a finite position."""
    ok, length, width = drawable_vehicles(v, s)
    x, y = np.asarray(v.x, dtype=float)[ok], np.asarray(v.y, dtype=float)[ok]
    heading = np.nan_to_num(np.asarray(v.heading, dtype=float)[ok], nan=0.0, posinf=0.0, neginf=0.0)
    out = MarkerArray()
    out.markers = [clear_all(stamp)] + box_markers(
        x, y, heading, length[ok], width[ok], s.box_height_m, VEHICLE_RGBA, "vehicles", stamp
    )
    if s.labels:
        routes = np.asarray(v.route)[ok]
        speed = np.asarray(v.speed, dtype=float)[ok]
        texts = [
            f"{route_codes.get(int(r), '?')} {sp:.1f} m/s" if math.isfinite(sp) else f"{route_codes.get(int(r), '?')}"
            for r, sp in zip(routes, speed)
        ]
        out.markers += label_markers(x, y, s.box_height_m + 0.8, texts, s.label_size_m, "vehicle_labels", stamp)
    return out


def ego_is_drawable(ego: np.ndarray) -> bool:
    """Whether the ego state has a finite pose (x, y, heading)."""
    ego = np.asarray(ego, dtype=float)
    return ego.shape == (6,) and bool(np.all(np.isfinite(ego[[0, 1, 4]])))


def ego_markers(ego: np.ndarray, s: VizSettings, stamp=None) -> MarkerArray:
    """The ego's box (namespace ``ego``) and label ``ego <speed> m/s``; only the DELETEALL when its pose is not
    finite."""
    out = MarkerArray()
    out.markers = [clear_all(stamp)]
    if not ego_is_drawable(ego):
        return out
    x, y, phi = np.array([ego[0]]), np.array([ego[1]]), np.array([ego[4]])
    out.markers += box_markers(
        x, y, phi, np.array([s.ego_length_m]), np.array([s.ego_width_m]), s.box_height_m, EGO_RGBA, "ego", stamp
    )
    if s.labels:
        v = float(ego[2])
        text = f"ego {v:.1f} m/s" if math.isfinite(v) else "ego"
        out.markers += label_markers(x, y, s.box_height_m + 0.8, [text], s.label_size_m, "ego_label", stamp)
    return out


POINT_FIELDS = ("x", "y", "z", "intensity")


def vehicle_points(v: VehicleArrays, s: VizSettings, stamp=None) -> PointCloud2:
    """The vehicles with a finite position as a cloud RViz and Foxglove draw: float32 fields x, y, z (half the
    box height) [m] and intensity = speed [m/s] (0 where not finite)."""
    ok, _, _ = drawable_vehicles(v, s)
    n = int(ok.sum())
    pts = np.empty((n, 4), dtype="<f4")
    pts[:, 0] = np.asarray(v.x, dtype=float)[ok]
    pts[:, 1] = np.asarray(v.y, dtype=float)[ok]
    pts[:, 2] = 0.5 * s.box_height_m
    pts[:, 3] = np.nan_to_num(np.asarray(v.speed, dtype=float)[ok], nan=0.0, posinf=0.0, neginf=0.0)
    msg = PointCloud2()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height, msg.width = 1, n
    msg.fields = [
        PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, name in enumerate(POINT_FIELDS)
    ]
    msg.is_bigendian = False
    msg.point_step = 16
    msg.row_step = 16 * n
    msg.data = pts.tobytes()
    msg.is_dense = True
    return msg


def ego_pose(ego: np.ndarray, stamp=None) -> PoseStamped:
    """The ego's pose in ``map`` (z = 0, yaw quaternion)."""
    msg = PoseStamped()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.position.x, msg.pose.position.y = float(ego[0]), float(ego[1])
    qz, qw = yaw_to_quaternion(float(ego[4]))
    msg.pose.orientation.z, msg.pose.orientation.w = float(qz), float(qw)
    return msg


def ego_odometry(ego: np.ndarray, s: VizSettings, stamp=None) -> Odometry:
    """The ego as odometry in ``map`` with child ``s.base_frame`` (the stack's own mapping, idc_control.msgs)."""
    msg = encode_ego_state(ego, stamp)
    msg.child_frame_id = s.base_frame
    return msg


def ego_transform(ego: np.ndarray, s: VizSettings, stamp=None) -> TransformStamped:
    """The transform ``map`` -> ``s.base_frame`` of the ego's pose."""
    msg = TransformStamped()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    msg.child_frame_id = s.base_frame
    msg.transform.translation.x, msg.transform.translation.y = float(ego[0]), float(ego[1])
    qz, qw = yaw_to_quaternion(float(ego[4]))
    msg.transform.rotation.z, msg.transform.rotation.w = float(qz), float(qw)
    return msg


# ------------------------------------------------------------------------------------------------ lights


@dataclass(frozen=True)
class LightLayout:
    """Where the lights of a scenario are drawn, computed once per scenario.

    Bars: one per (inbound lane, movement) on the stop line, the lane's width split among its movements.
    Lamps: per approach (arm), one per signal group of its movements, stacked beside the road.
    """

    bar_xy: np.ndarray  # (B, 2) centre [m]
    bar_heading: np.ndarray  # (B,) [rad], travel direction of the lane
    bar_width: np.ndarray  # (B,) across the lane [m]
    bar_group: tuple[str, ...]  # (B,) signal group
    lamp_xy: np.ndarray  # (L, 2) [m]
    lamp_z: np.ndarray  # (L,) [m]
    lamp_group: tuple[str, ...]  # (L,)
    arm_names: tuple[str, ...]  # (A,)
    arm_label_xy: np.ndarray  # (A, 2) [m]
    arm_label_z: np.ndarray  # (A,) [m]
    arm_groups: tuple[tuple[str, ...], ...]  # (A,) the groups of each approach, as its lamps stack

    @property
    def groups(self) -> tuple[str, ...]:
        """Every signal group drawn, once each."""
        return tuple(dict.fromkeys(self.bar_group))


BAR_DEPTH_M = 0.6  # along the lane [m]
BAR_GAP_M = 0.15  # between the bars of neighbouring movements [m]


def light_layout(scenario: Scenario, s: VizSettings) -> LightLayout:
    """The bars and lamps of ``scenario``'s signal-controlled movements (a movement without a signal group is
    not drawn)."""
    bar_xy, bar_heading, bar_width, bar_group = [], [], [], []
    lamp_xy, lamp_z, lamp_group = [], [], []
    arm_names, label_xy, label_z, arm_groups = [], [], [], []
    for arm in scenario.spec.arms:
        out_dir = np.array([math.cos(math.radians(arm.direction_deg)), math.sin(math.radians(arm.direction_deg))])
        right_of_in = np.array([-out_dir[1], out_dir[0]])  # right of the inbound travel direction
        groups: list[str] = []
        for i, spec in enumerate(arm.lanes_in):
            lane = scenario.lanes[f"{arm.id}_in_{i}"]
            k = len(spec.movements)
            for j, movement in enumerate(spec.movements):
                try:
                    group = scenario.signal_group_of(arm.id, movement)
                except KeyError:
                    continue
                offset = -0.5 * lane.width_m + (j + 0.5) * lane.width_m / k
                bar_xy.append(lane.end + offset * right_of_in)
                bar_heading.append(lane.heading)
                bar_width.append(max(lane.width_m / k - BAR_GAP_M, 0.1))
                bar_group.append(group)
                if group not in groups:
                    groups.append(group)
        if not groups:
            continue
        road_in = sum(ln.width_m for ln in arm.lanes_in)
        base = arm.stop_line_m * out_dir + (road_in + s.lamp_offset_m) * right_of_in
        step = 1.2 * s.lamp_size_m
        for j, group in enumerate(groups):
            lamp_xy.append(base)
            lamp_z.append(s.lamp_height_m + j * step)
            lamp_group.append(group)
        arm_names.append(arm.id)
        label_xy.append(base)
        label_z.append(s.lamp_height_m + len(groups) * step + 0.5 * s.label_size_m)
        arm_groups.append(tuple(groups))
    as2 = lambda a: np.asarray(a, dtype=float).reshape(-1, 2)  # noqa: E731
    return LightLayout(
        as2(bar_xy),
        np.asarray(bar_heading, dtype=float),
        np.asarray(bar_width, dtype=float),
        tuple(bar_group),
        as2(lamp_xy),
        np.asarray(lamp_z, dtype=float),
        tuple(lamp_group),
        tuple(arm_names),
        as2(label_xy),
        np.asarray(label_z, dtype=float),
        tuple(arm_groups),
    )


def light_rgba(state: str | None) -> tuple[float, float, float, float]:
    """Colour of a light state (red, yellow, green); grey for a group without a state."""
    return LIGHT_RGBA.get(state, UNKNOWN_RGBA) if state is not None else UNKNOWN_RGBA


def light_text(group: str, state: str | None, seconds: float | None) -> str:
    """``ns green 12 s`` (seconds to the next change, when finite), ``ns ?`` for a group without a state."""
    if state is None:
        return f"{group} ?"
    if seconds is not None and math.isfinite(seconds):
        return f"{group} {state} {max(seconds, 0.0):.0f} s"
    return f"{group} {state}"


def light_markers(
    layout: LightLayout, states: Mapping[str, str], seconds: Mapping[str, float], s: VizSettings, stamp=None
) -> MarkerArray:
    """Bars (namespace ``light_bars``) and lamps (``lamps``) coloured by ``states`` (group -> red/yellow/green;
    a group missing there is grey), and with ``s.labels`` one label per approach (``light_labels``)."""
    out = MarkerArray()
    out.markers = [clear_all(stamp)]
    for i, group in enumerate(layout.bar_group):
        m = _marker(Marker.CUBE, "light_bars", i, stamp)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (
            float(layout.bar_xy[i, 0]),
            float(layout.bar_xy[i, 1]),
            0.05,
        )
        qz, qw = yaw_to_quaternion(float(layout.bar_heading[i]))
        m.pose.orientation.z, m.pose.orientation.w = float(qz), float(qw)
        m.scale.x, m.scale.y, m.scale.z = BAR_DEPTH_M, float(layout.bar_width[i]), 0.1
        m.color = _color(light_rgba(states.get(group)))
        out.markers.append(m)
    for i, group in enumerate(layout.lamp_group):
        m = _marker(Marker.SPHERE, "lamps", i, stamp)
        m.pose.position.x, m.pose.position.y = float(layout.lamp_xy[i, 0]), float(layout.lamp_xy[i, 1])
        m.pose.position.z = float(layout.lamp_z[i])
        m.scale.x = m.scale.y = m.scale.z = s.lamp_size_m
        m.color = _color(light_rgba(states.get(group)))
        out.markers.append(m)
    if s.labels and layout.arm_names:
        texts = [
            f"{arm}: " + ", ".join(light_text(g, states.get(g), seconds.get(g)) for g in groups)
            for arm, groups in zip(layout.arm_names, layout.arm_groups)
        ]
        out.markers += label_markers(
            layout.arm_label_xy[:, 0],
            layout.arm_label_xy[:, 1],
            layout.arm_label_z,
            texts,
            s.label_size_m,
            "light_labels",
            stamp,
        )
    return out


def route_codes(scenario: Scenario) -> dict[int, str]:
    """Route index (as on ``idc/surrounding_vehicles``) -> route code (``dl``, ``ud``, ...)."""
    return {r.index: r.code for r in scenario.routes.values()}
