"""Candidate paths <-> ROS messages (docs/ARCHITECTURE.md: ``/idc/candidate_paths``). Producer and consumers use these.

``trajectory_msgs/MultiDOFJointTrajectory``: ``joint_names`` = candidate ids; ``points[k].transforms[i]`` =
pose of candidate i at sample k (map frame, heading as a yaw quaternion); ``points[k].velocities[i].linear.x``
= expected speed. All candidates are resampled to the same number of samples. ``time_from_start`` of
sample k carries no meaning and stays zero.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from geometry_msgs.msg import Point, Transform, Twist
from std_msgs.msg import ColorRGBA
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

from .path import Path

FRAME_ID = "map"


def yaw_to_quaternion(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z, w) of the quaternion of a rotation by ``yaw`` [rad] about +z."""
    return np.sin(0.5 * yaw), np.cos(0.5 * yaw)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw [rad] of a quaternion (ZYX convention)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def common_resample(paths: Sequence[Path]) -> list[Path]:
    """Paths resampled to the largest point count among them (what the message carries)."""
    n = max(p.n for p in paths)
    return [p if p.n == n else p.resample(n) for p in paths]


def encode_candidates(paths: Sequence[Path], stamp=None) -> MultiDOFJointTrajectory:
    """Message for ``paths`` (each resampled to a common count, see :func:`common_resample`)."""
    if not paths:
        raise ValueError("no candidate paths to encode")
    paths = common_resample(paths)
    msg = MultiDOFJointTrajectory()
    msg.header.frame_id = FRAME_ID
    if stamp is not None:
        msg.header.stamp = stamp
    msg.joint_names = [p.id for p in paths]
    xy = np.stack([p.xy for p in paths], axis=1)  # (N, K, 2)
    qz, qw = yaw_to_quaternion(np.stack([p.heading for p in paths], axis=1))
    speed = np.stack([p.speed for p in paths], axis=1)
    points = []
    for k in range(xy.shape[0]):
        pt = MultiDOFJointTrajectoryPoint()
        transforms, velocities = [], []
        for i in range(len(paths)):
            tf = Transform()
            tf.translation.x = float(xy[k, i, 0])
            tf.translation.y = float(xy[k, i, 1])
            tf.rotation.z = float(qz[k, i])
            tf.rotation.w = float(qw[k, i])
            transforms.append(tf)
            tw = Twist()
            tw.linear.x = float(speed[k, i])
            velocities.append(tw)
        pt.transforms = transforms
        pt.velocities = velocities
        points.append(pt)
    msg.points = points
    return msg


def decode_candidates(msg: MultiDOFJointTrajectory) -> list[Path]:
    """Paths from a ``/idc/candidate_paths`` message.

    Raises:
        ValueError: the message is malformed (wrong frame, ragged samples, non-finite or repeated points).
    """
    if msg.header.frame_id not in (FRAME_ID, ""):
        raise ValueError(f"candidate paths in frame {msg.header.frame_id!r}, expected {FRAME_ID!r}")
    k = len(msg.joint_names)
    if k == 0 or len(msg.points) < 2:
        raise ValueError("candidate paths message has no candidates or fewer than 2 samples")
    n = len(msg.points)
    xy = np.empty((k, n, 2))
    yaw = np.empty((k, n))
    speed = np.empty((k, n))
    for j, pt in enumerate(msg.points):
        if len(pt.transforms) != k or len(pt.velocities) != k:
            raise ValueError(f"sample {j} has {len(pt.transforms)} poses / {len(pt.velocities)} speeds, expected {k}")
        for i, (tf, tw) in enumerate(zip(pt.transforms, pt.velocities)):
            xy[i, j] = (tf.translation.x, tf.translation.y)
            r = tf.rotation
            yaw[i, j] = quaternion_to_yaw(r.x, r.y, r.z, r.w)
            speed[i, j] = tw.linear.x
    return [Path(name, xy[i], yaw[i], speed[i]) for i, name in enumerate(msg.joint_names)]


_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74))


def candidate_markers(paths: Sequence[Path], stamp=None, namespace: str = "candidates", step: int = 5) -> MarkerArray:
    """RViz markers: one line strip per candidate (every ``step``-th point) and a text label at its end.

    Starts with a DELETEALL so that a task switch with fewer candidates leaves no stale strips.
    """
    out = MarkerArray()
    clear = Marker()
    clear.header.frame_id = FRAME_ID
    clear.action = Marker.DELETEALL
    out.markers.append(clear)
    for i, p in enumerate(paths):
        color = _COLORS[i % len(_COLORS)]
        line = Marker()
        line.header.frame_id = FRAME_ID
        if stamp is not None:
            line.header.stamp = stamp
        line.ns = namespace
        line.id = 2 * i
        line.type = Marker.LINE_STRIP
        line.action = Marker.ADD
        line.pose.orientation.w = 1.0
        line.scale.x = 0.3
        line.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=0.9)
        idx = np.unique(np.r_[np.arange(0, p.n, step), p.n - 1])
        line.points = [Point(x=float(x), y=float(y), z=0.05) for x, y in p.xy[idx]]
        out.markers.append(line)
        label = Marker()
        label.header = line.header
        label.ns = namespace
        label.id = 2 * i + 1
        label.type = Marker.TEXT_VIEW_FACING
        label.action = Marker.ADD
        label.pose.position.x, label.pose.position.y = float(p.xy[-1, 0]), float(p.xy[-1, 1])
        label.pose.position.z = 1.0
        label.pose.orientation.w = 1.0
        label.scale.z = 1.5
        label.color = line.color
        label.text = p.id
        out.markers.append(label)
    return out
