"""The stack's state and command messages <-> numpy (docs/ARCHITECTURE.md, topic table). One place for each mapping.

The bridge produces ego state, surrounding vehicles and traffic lights, the tracker produces the command;
both sides call these functions (they live here, below both in the dependency order). No rclpy: only
message types.

* ``/idc/ego_state`` nav_msgs/Odometry: frame ``map``, child ``base_link`` (CG); twist in base_link:
  linear.x = v_lon, linear.y = v_lat, angular.z = yaw rate.
* ``/idc/surrounding_vehicles`` sensor_msgs/PointCloud2: one point per vehicle with named fields
  id (uint32), x, y, heading, speed (float64), length, width (float32), route (int32 route index).
* ``/idc/traffic_lights`` sensor_msgs/JointState: name = signal group, position = 0 red / 1 yellow /
  2 green, velocity = seconds to the next change (NaN unknown, +inf never).
* ``/idc/control_cmd`` trajectory_msgs/JointTrajectory: joints ``front_wheel_angle`` [rad] and
  ``acceleration`` [m/s^2]; points[0] = command now, later points the shield horizon (0.1 s apart).
"""

from __future__ import annotations

import math
import zlib
import numpy as np
from builtin_interfaces.msg import Duration
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState, PointCloud2, PointField
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from idc_planning.path_msgs import FRAME_ID, quaternion_to_yaw
from idc_planning.scenario import CODE_LIGHT

from .situation import VehicleArrays

CMD_JOINTS = ("front_wheel_angle", "acceleration")

VEHICLE_DTYPE = np.dtype(
    [
        ("id", "<u4"),
        ("x", "<f8"),
        ("y", "<f8"),
        ("heading", "<f8"),
        ("speed", "<f8"),
        ("length", "<f4"),
        ("width", "<f4"),
        ("route", "<i4"),
    ]
)
_PF = {"<u4": PointField.UINT32, "<f8": PointField.FLOAT64, "<f4": PointField.FLOAT32, "<i4": PointField.INT32}


class MessageError(ValueError):
    """A message cannot be decoded (wrong frame, layout or sizes); the text says what was wrong."""


# ---------------------------------------------------------------------------------------- ego state


def encode_ego_state(ego: np.ndarray, stamp=None) -> Odometry:
    msg = Odometry()
    msg.header.frame_id = FRAME_ID
    msg.child_frame_id = "base_link"
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(ego[0]), float(ego[1])
    msg.pose.pose.orientation.z = math.sin(0.5 * float(ego[4]))
    msg.pose.pose.orientation.w = math.cos(0.5 * float(ego[4]))
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(ego[2]), float(ego[3])
    msg.twist.twist.angular.z = float(ego[5])
    return msg


def decode_ego_state(msg: Odometry) -> np.ndarray:
    """[p_x, p_y, v_lon, v_lat, phi, omega]; may contain non-finite values (the caller checks)."""
    if msg.header.frame_id not in (FRAME_ID, ""):
        raise MessageError(f"ego state in frame {msg.header.frame_id!r}, expected {FRAME_ID!r}")
    p, q, tw = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    return np.array([p.x, p.y, tw.linear.x, tw.linear.y, quaternion_to_yaw(q.x, q.y, q.z, q.w), tw.angular.z])


# ----------------------------------------------------------------------------------------- vehicles


def vehicle_id_code(vid: str) -> int:
    """Stable 32-bit code of a vehicle id string (CRC-32)."""
    return zlib.crc32(vid.encode()) & 0xFFFFFFFF


def encode_vehicles(v: VehicleArrays, stamp=None) -> PointCloud2:
    n = len(v.x)
    rec = np.zeros(n, VEHICLE_DTYPE)
    rec["id"] = [vehicle_id_code(i) for i in v.ids] if len(v.ids) == n else np.arange(n)
    for f in ("x", "y", "heading", "speed", "route"):
        rec[f] = getattr(v, f)
    rec["length"] = v.length if v.length is not None else 4.8
    rec["width"] = v.width if v.width is not None else 2.0
    msg = PointCloud2()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height, msg.width = 1, n
    layout, names = VEHICLE_DTYPE.fields, VEHICLE_DTYPE.names
    if layout is None or names is None:
        raise TypeError(f"VEHICLE_DTYPE must be a structured dtype, got {VEHICLE_DTYPE}")
    msg.fields = [
        PointField(name=name, offset=layout[name][1], datatype=_PF[layout[name][0].str], count=1) for name in names
    ]
    msg.is_bigendian = False
    msg.point_step = VEHICLE_DTYPE.itemsize
    msg.row_step = msg.point_step * n
    msg.data = rec.tobytes()
    msg.is_dense = True
    return msg


def decode_vehicles(msg: PointCloud2) -> VehicleArrays:
    """Vehicles from the point cloud; the fields are found by name, so their order may differ."""
    if msg.header.frame_id not in (FRAME_ID, ""):
        raise MessageError(f"vehicles in frame {msg.header.frame_id!r}, expected {FRAME_ID!r}")
    n = msg.width * msg.height
    fields = {f.name: f for f in msg.fields}
    missing = [f for f in ("x", "y", "heading", "speed", "route") if f not in fields]
    if missing:
        raise MessageError(f"vehicle cloud lacks fields {missing}")
    inv = {v: k for k, v in _PF.items()}
    try:
        dtype = np.dtype(
            {
                "names": list(fields),
                "formats": [inv[f.datatype] for f in fields.values()],
                "offsets": [f.offset for f in fields.values()],
                "itemsize": msg.point_step,
            }
        )
    except KeyError as exc:
        raise MessageError(f"vehicle cloud has an unsupported field type: {exc}") from None
    data = bytes(msg.data)
    if len(data) < n * msg.point_step or msg.point_step < dtype.itemsize:
        raise MessageError(f"vehicle cloud has {len(data)} bytes for {n} points of {msg.point_step}")
    rec = np.frombuffer(data, dtype=dtype, count=n)
    get = lambda k, d: rec[k].astype(float) if k in fields else np.full(n, d)  # noqa: E731
    return VehicleArrays(
        get("x", 0),
        get("y", 0),
        get("heading", 0),
        get("speed", 0),
        rec["route"].astype(int),
        get("length", 4.8),
        get("width", 2.0),
        [str(i) for i in rec["id"]] if "id" in fields else [],
    )


# ------------------------------------------------------------------------------------------- lights


def encode_lights(states: dict[str, tuple[int, float]], stamp=None) -> JointState:
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = list(states)
    msg.position = [float(c) for c, _ in states.values()]
    msg.velocity = [float(t) for _, t in states.values()]
    return msg


def decode_lights(msg: JointState) -> dict[str, str]:
    """Signal group -> red/yellow/green; an unknown code is dropped (a missing group counts as red)."""
    out = {}
    for name, code in zip(msg.name, msg.position):
        if math.isfinite(code) and int(round(code)) in CODE_LIGHT:
            out[name] = CODE_LIGHT[int(round(code))]
    return out


# ------------------------------------------------------------------------------------------ command


def encode_command(u_seq: np.ndarray, stamp=None, dt: float = 0.1) -> JointTrajectory:
    """points[0] = the command, later points the predicted sequence."""
    msg = JointTrajectory()
    msg.header.frame_id = "base_link"
    if stamp is not None:
        msg.header.stamp = stamp
    msg.joint_names = list(CMD_JOINTS)
    pts = []
    for k, (d, a) in enumerate(np.asarray(u_seq, dtype=float)):
        p = JointTrajectoryPoint()
        p.positions = [float(d), float(a)]
        ns = int(round(k * dt * 1e9))
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        pts.append(p)
    msg.points = pts
    return msg


def decode_command(msg: JointTrajectory) -> np.ndarray:
    """The sequence (n, 2) [rad, m/s^2] in joint order front_wheel_angle, acceleration."""
    try:
        idx = [list(msg.joint_names).index(j) for j in CMD_JOINTS]
    except ValueError:
        raise MessageError(f"command joints {list(msg.joint_names)}, expected {list(CMD_JOINTS)}") from None
    if not msg.points:
        raise MessageError("command has no points")
    out = []
    for p in msg.points:
        if len(p.positions) != len(msg.joint_names):
            raise MessageError("command point has the wrong number of positions")
        out.append([p.positions[i] for i in idx])
    return np.asarray(out, dtype=float)


def encode_path(xy: np.ndarray, heading: np.ndarray, stamp=None, step: int = 5) -> PathMsg:
    msg = PathMsg()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    poses = []
    idx = np.unique(np.r_[np.arange(0, len(xy), step), len(xy) - 1])
    for i in idx:
        ps = PoseStamped()
        ps.header = msg.header
        ps.pose.position.x, ps.pose.position.y = float(xy[i, 0]), float(xy[i, 1])
        ps.pose.orientation.z, ps.pose.orientation.w = math.sin(0.5 * heading[i]), math.cos(0.5 * heading[i])
        poses.append(ps)
    msg.poses = poses
    return msg
