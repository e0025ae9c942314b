"""What the viz node draws, built from constructed inputs (idc_bridge.viz), the ros2msg schemas it serves to
Foxglove (idc_bridge.ros2msg), and the shipped RViz and Foxglove layouts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from visualization_msgs.msg import Marker

from idc_bridge import viz
from idc_bridge.ros2msg import MessageDefinitionError, field_types, message_definition, type_name
from idc_control.situation import VehicleArrays
from idc_planning.path_msgs import quaternion_to_yaw

S = viz.VizSettings()


def _yaw(pose) -> float:
    q = pose.orientation
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def _by_ns(markers, ns):
    return [m for m in markers if m.ns == ns]


def _vehicles(**overrides) -> VehicleArrays:
    base = dict(
        x=np.array([10.0, np.nan, -3.0]),
        y=np.array([-20.0, 0.0, 7.5]),
        heading=np.array([math.pi / 2, 0.0, -2.5]),
        speed=np.array([4.25, 1.0, np.nan]),
        route=np.array([0, 1, -1]),
        length=np.array([4.8, 4.8, 12.0]),
        width=np.array([2.0, 2.0, 2.5]),
        ids=["1", "2", "3"],
    )
    base.update(overrides)
    return VehicleArrays(**base)


# ------------------------------------------------------------------------------------------------ boxes


def test_vehicle_boxes_have_the_vehicles_pose_size_and_heading(crossroad):
    codes = viz.route_codes(crossroad)
    msg = viz.vehicle_markers(_vehicles(), codes, S)
    assert msg.markers[0].action == Marker.DELETEALL  # a vehicle that left leaves no box behind
    boxes = _by_ns(msg.markers, "vehicles")
    assert [b.type for b in boxes] == [Marker.CUBE, Marker.CUBE]  # the one without a position is not drawn
    assert [b.id for b in boxes] == [0, 1]
    first, second = boxes
    assert (first.pose.position.x, first.pose.position.y) == (10.0, -20.0)
    assert first.pose.position.z == pytest.approx(S.box_height_m / 2)  # standing on the ground
    assert _yaw(first.pose) == pytest.approx(math.pi / 2)
    assert _yaw(second.pose) == pytest.approx(-2.5)
    assert (first.scale.x, first.scale.y, first.scale.z) == (4.8, 2.0, S.box_height_m)
    assert (second.scale.x, second.scale.y) == (12.0, 2.5)  # length along the heading
    assert all(b.header.frame_id == "map" and b.color.a > 0 for b in boxes)
    labels = _by_ns(msg.markers, "vehicle_labels")
    code0 = next(r.code for r in crossroad.routes.values() if r.index == 0)
    assert [lb.text for lb in labels] == [f"{code0} 4.2 m/s", "?"]  # unknown route and speed
    assert labels[0].type == Marker.TEXT_VIEW_FACING and labels[0].pose.position.z > S.box_height_m


def test_a_vehicle_without_a_usable_size_or_heading_is_drawn_at_the_defaults():
    v = _vehicles(
        length=np.array([0.0, 4.8, np.nan]),
        width=np.array([-1.0, 2.0, np.inf]),
        heading=np.array([np.nan, 0.0, np.inf]),
    )
    boxes = _by_ns(viz.vehicle_markers(v, {}, S).markers, "vehicles")
    for b in boxes:
        assert (b.scale.x, b.scale.y) == (S.default_length_m, S.default_width_m)
        assert _yaw(b.pose) == 0.0
    v = _vehicles(length=None, width=None)
    boxes = _by_ns(viz.vehicle_markers(v, {}, S).markers, "vehicles")
    assert [(b.scale.x, b.scale.y) for b in boxes] == [(S.default_length_m, S.default_width_m)] * 2


def test_no_vehicles_only_clears():
    msg = viz.vehicle_markers(VehicleArrays.empty(), {}, S)
    assert [m.action for m in msg.markers] == [Marker.DELETEALL]
    assert viz.vehicle_points(VehicleArrays.empty(), S).width == 0


def test_labels_can_be_switched_off():
    s = viz.VizSettings(labels=False)
    assert not [m for m in viz.vehicle_markers(_vehicles(), {}, s).markers if m.type == Marker.TEXT_VIEW_FACING]
    assert not [m for m in viz.ego_markers(np.zeros(6), s).markers if m.type == Marker.TEXT_VIEW_FACING]


def test_ego_box_pose_and_transform():
    ego = np.array([1.875, -30.0, 5.0, 0.1, 1.2, 0.05])
    s = viz.VizSettings(ego_length_m=4.5, ego_width_m=1.9, base_frame="ego_cg")
    msg = viz.ego_markers(ego, s)
    assert msg.markers[0].action == Marker.DELETEALL
    (box,) = _by_ns(msg.markers, "ego")
    assert (box.pose.position.x, box.pose.position.y) == (1.875, -30.0)
    assert _yaw(box.pose) == pytest.approx(1.2)
    assert (box.scale.x, box.scale.y) == (4.5, 1.9)
    assert _by_ns(msg.markers, "ego_label")[0].text == "ego 5.0 m/s"

    pose = viz.ego_pose(ego)
    assert pose.header.frame_id == "map"
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (1.875, -30.0, 0.0)
    assert _yaw(pose.pose) == pytest.approx(1.2)
    odom = viz.ego_odometry(ego, s)
    assert (odom.header.frame_id, odom.child_frame_id) == ("map", "ego_cg")
    assert odom.twist.twist.linear.x == 5.0 and _yaw(odom.pose.pose) == pytest.approx(1.2)
    tf = viz.ego_transform(ego, s)
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "ego_cg")
    assert (tf.transform.translation.x, tf.transform.translation.y) == (1.875, -30.0)
    r = tf.transform.rotation
    assert quaternion_to_yaw(r.x, r.y, r.z, r.w) == pytest.approx(1.2)


@pytest.mark.parametrize("bad", [0, 1, 4])
def test_an_ego_without_a_finite_pose_is_not_drawn(bad):
    ego = np.array([1.0, 2.0, 3.0, 0.0, 0.5, 0.0])
    ego[bad] = np.nan
    assert not viz.ego_is_drawable(ego)
    assert [m.action for m in viz.ego_markers(ego, S).markers] == [Marker.DELETEALL]
    ego[bad] = 0.0
    ego[2] = np.nan  # a speed unknown: still drawn, label without it
    assert viz.ego_is_drawable(ego)
    assert _by_ns(viz.ego_markers(ego, S).markers, "ego_label")[0].text == "ego"


# ----------------------------------------------------------------------------------------------- lights


def _rgba(m):
    return (round(m.color.r, 3), round(m.color.g, 3), round(m.color.b, 3), round(m.color.a, 3))


def test_light_bars_stand_on_each_inbound_lane_at_its_stop_line(crossroad):
    layout = viz.light_layout(crossroad, S)
    inbound = [ln for ln in crossroad.lanes.values() if ln.inbound]
    assert len(layout.bar_group) == len(inbound)  # the crossroad's lanes have one movement each
    for lane in inbound:
        d = np.linalg.norm(layout.bar_xy - lane.end, axis=1)
        i = int(np.argmin(d))
        assert d[i] < 1e-9
        assert layout.bar_heading[i] == pytest.approx(lane.heading)
        assert layout.bar_group[i] == crossroad.signal_group_of(lane.arm, lane.movements[0])
    south = [i for i, (x, y) in enumerate(layout.bar_xy) if y == pytest.approx(-25.0)]
    assert sorted(layout.bar_xy[south, 0]) == pytest.approx([1.875, 5.625, 9.375])
    # one lamp per approach and group, right of the outermost inbound lane (south arm: x > 11.25)
    assert layout.arm_groups == (("ns", "right"), ("ew", "right"), ("ns", "right"), ("ew", "right"))
    south_lamps = [i for i, (x, y) in enumerate(layout.lamp_xy) if y == pytest.approx(-25.0)]
    assert layout.lamp_xy[south_lamps, 0] == pytest.approx([11.25 + S.lamp_offset_m] * 2)
    assert layout.lamp_z[south_lamps[1]] > layout.lamp_z[south_lamps[0]]  # stacked, not overlapping


def test_a_lane_with_two_movements_gets_a_bar_per_movement(scenarios):
    sc = scenarios["testroad"]
    layout = viz.light_layout(sc, S)
    lane = sc.lanes["south_in_1"]  # straight and right
    d = np.linalg.norm(layout.bar_xy - lane.end, axis=1)
    near = np.flatnonzero(d < lane.width_m / 2)
    assert sorted(layout.bar_group[i] for i in near) == ["ns", "right"]
    assert layout.bar_width[near] == pytest.approx([lane.width_m / 2 - viz.BAR_GAP_M] * 2)
    assert d[near] == pytest.approx([lane.width_m / 4] * 2)  # side by side, each in its half of the lane


def test_lights_are_coloured_by_state_and_grey_without_one(crossroad):
    layout = viz.light_layout(crossroad, S)
    msg = viz.light_markers(layout, {"ns": "green", "ew": "yellow"}, {"ns": 12.4, "ew": math.nan}, S)
    assert msg.markers[0].action == Marker.DELETEALL
    bars, lamps = _by_ns(msg.markers, "light_bars"), _by_ns(msg.markers, "lamps")
    assert len(bars) == len(layout.bar_group) and len(lamps) == len(layout.lamp_group)
    want = {"ns": viz.LIGHT_RGBA["green"], "ew": viz.LIGHT_RGBA["yellow"], "right": viz.UNKNOWN_RGBA}
    for m, g in zip(bars, layout.bar_group):
        assert _rgba(m) == pytest.approx(want[g])
        assert m.type == Marker.CUBE and m.scale.y > 1.0
    for m, g in zip(lamps, layout.lamp_group):
        assert _rgba(m) == pytest.approx(want[g]) and m.type == Marker.SPHERE
    labels = {m.text.split(":")[0]: m.text for m in _by_ns(msg.markers, "light_labels")}
    assert labels["south"] == "south: ns green 12 s, right ?"
    assert labels["east"] == "east: ew yellow, right ?"
    red = viz.light_markers(layout, {"ns": "red", "ew": "red", "right": "red"}, {}, S)
    assert {_rgba(m) for m in _by_ns(red.markers, "light_bars")} == {viz.LIGHT_RGBA["red"]}


# ------------------------------------------------------------------------------------------ point cloud


def test_vehicle_points_are_float32_xyz_with_speed_as_intensity():
    msg = viz.vehicle_points(_vehicles(), S)
    assert msg.header.frame_id == "map"
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, 7, 1),
        ("y", 4, 7, 1),
        ("z", 8, 7, 1),
        ("intensity", 12, 7, 1),
    ]  # 7 = FLOAT32
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 2, 16, 32)
    assert not msg.is_bigendian
    pts = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(-1, 4)
    assert pts.tolist() == [[10.0, -20.0, S.box_height_m / 2, 4.25], [-3.0, 7.5, S.box_height_m / 2, 0.0]]


# ------------------------------------------------------------------------------------------------ ros2msg


def test_message_definitions_decode_what_rclpy_serializes():
    mcap_ros2 = pytest.importorskip("mcap_ros2._dynamic")
    from rclpy.serialization import serialize_message

    ego = np.array([3.0, -40.0, 6.0, 0.0, 1.5, 0.0])
    cases = [
        (viz.vehicle_markers(_vehicles(), {0: "dl"}, S), lambda m: m.markers[1].scale.x, 4.8),
        (viz.vehicle_points(_vehicles(), S), lambda m: m.point_step, 16),
        (viz.ego_odometry(ego, S), lambda m: m.pose.pose.position.y, -40.0),
        (viz.ego_pose(ego), lambda m: m.pose.position.x, 3.0),
    ]
    for msg, read, expected in cases:
        name = type_name(msg)
        decoders = mcap_ros2.generate_dynamic(name, message_definition(name))
        assert read(decoders[name](serialize_message(msg))) == expected, name


def test_field_types_skip_constants_comments_and_primitives():
    text = (
        "# a comment with geometry_msgs/Point\nint8 RED = 0\nuint8 GREEN=1\nstring<=8 name\n"
        "geometry_msgs/Point[] points  # trailing\nColorRGBA[4] colors\nfloat64 x 0.5\nbuiltin_interfaces/Time t\n"
    )
    assert field_types(text, "std_msgs") == ["geometry_msgs/Point", "std_msgs/ColorRGBA", "builtin_interfaces/Time"]
    assert field_types("Header header\nPoint p\n", "geometry_msgs") == ["std_msgs/Header", "geometry_msgs/Point"]


def test_definitions_name_every_used_type_once():
    text = message_definition("visualization_msgs/msg/MarkerArray")
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    assert "MSG: visualization_msgs/Marker" in headers and "MSG: geometry_msgs/Point" in headers
    assert len(headers) == len(set(headers))
    assert text.count("=" * 80) == len(headers)


def test_an_unknown_message_type_names_what_is_missing():
    with pytest.raises(MessageDefinitionError, match="no_such_msgs/msg/Thing"):
        message_definition("no_such_msgs/msg/Thing")
    with pytest.raises(MessageDefinitionError, match="expected package/msg/Type"):
        message_definition("Thing")


# ------------------------------------------------------------------------------------------------ layouts


def _rviz_topics(displays):
    for d in displays:
        if "Displays" in d:
            yield from _rviz_topics(d["Displays"])
        elif isinstance(d.get("Topic"), dict):
            yield d["Topic"]["Value"], d


def test_rviz_layout_draws_every_topic_in_the_map_frame(repo_root):
    cfg = yaml.safe_load((repo_root / "config" / "rviz" / "idc.rviz").read_text())
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "map"
    shown = dict(_rviz_topics(vm["Displays"]))
    assert set(shown) >= {f"/{t}" for t in viz.SHOWN}
    # the candidates are published once (latched): a volatile subscription would never see them
    assert shown["/idc/candidate_paths/markers"]["Topic"]["Durability Policy"] == "Transient Local"
    klass = {
        "MarkerArray": "MarkerArray",
        "PointCloud2": "PointCloud2",
        "PoseStamped": "Pose",
        "Odometry": "Odometry",
        "Path": "Path",
    }
    for topic, kind in viz.SHOWN.items():
        assert shown[f"/{topic}"]["Class"] == f"rviz_default_plugins/{klass[kind.__name__]}", topic
    on = {t for t, d in shown.items() if d["Enabled"]}
    assert on >= {f"/{t}" for t in viz.FROM_THE_STACK} | {"/idc/viz/vehicles", "/idc/viz/ego", "/idc/viz/lights"}


def _panel_ids(node):
    if isinstance(node, str):
        yield node
    else:
        yield from _panel_ids(node["first"])
        yield from _panel_ids(node["second"])


def test_foxglove_layout_draws_every_topic(repo_root):
    layout = json.loads((repo_root / "config" / "foxglove" / "idc_layout.json").read_text())
    panels = set(_panel_ids(layout["layout"]))
    assert panels == set(layout["configById"])  # every panel placed, none missing a configuration
    (three_d,) = [p for p in panels if p.startswith("3D!")]
    cfg = layout["configById"][three_d]
    assert cfg["followTf"] == "map"
    topics = cfg["topics"]
    assert set(topics) >= {f"/{t}" for t in viz.SHOWN}
    visible = {t for t, c in topics.items() if c.get("visible")}
    assert visible >= {f"/{t}" for t in viz.FROM_THE_STACK} | {"/idc/viz/vehicles", "/idc/viz/ego", "/idc/viz/lights"}
    plot = next(c for p, c in layout["configById"].items() if p.startswith("Plot!"))
    assert {p["value"].split(".")[0] for p in plot["paths"]} == {"/idc/ego_state", "/idc/control_cmd"}
    diag = next(c for p, c in layout["configById"].items() if p.startswith("DiagnosticSummary!"))
    assert diag["topicToRender"] == "/diagnostics"
