"""One complete closed-loop episode through all four ROS 2 nodes (planner, tracker, bridge, vehicle_sim), each in
its own process, recorded; the recording replayed off-line through fusion and the tracker."""

import json

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

#: what the stack publishes under its namespace (the recorder must hold each)
STACK_TOPICS = (
    "idc/ego_state",
    "idc/surrounding_vehicles",
    "idc/traffic_lights",
    "idc/control_cmd",
    "idc/candidate_paths",
    "idc/selected_path",
    "idc/engage_state",
    "idc/episode",
    "idc/tracker/markers",
)


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """One short recorded episode: (summary, output folder)."""
    from idc_bridge.closed_loop import run

    out = tmp_path_factory.mktemp("closed_loop")
    mp = pytest.MonkeyPatch()
    mp.setenv("IDC_CACHE_DIR", str(out / "cache"))
    try:
        s = run(
            task="left",
            out=str(out),
            seed=3,
            start_before_stop_m=30.0,
            start_speed_mps=4.0,
            animation=False,
            max_steps=40,
            timeout_s=240,
            record=True,
        )
    finally:
        mp.undo()
    return s, out


def test_episode_through_all_nodes(episode):
    s, out = episode
    assert s["through"] == "ROS 2 nodes"
    assert s["outcome"] in {"passed", "collision", "off_road", "red_light", "timeout"}
    assert s["bridge"]["steps"] == s["steps"] and 1 <= s["steps"] <= 40
    log = json.loads((out / "episode.json").read_text())
    ego = np.asarray(log["ego"])
    cmd = np.asarray(log["command"])
    # the car moved under the tracker's commands, all of which were finite and inside the limits
    assert len(ego) >= min(s["steps"], 10) and np.all(np.isfinite(cmd))
    assert np.all(np.abs(cmd[:, 0]) <= 0.4 + 1e-9) and np.all((cmd[:, 1] >= -3.0 - 1e-9) & (cmd[:, 1] <= 1.5 + 1e-9))
    assert ego[-1, 1] > ego[0, 1]  # it drove north from its start on the south arm (or stayed and braked)
    assert s["tracker_ms_p99"] is not None and (out / "summary.json").exists()
    assert (out / "episode.png").stat().st_size > 10_000


def test_each_node_ran_in_its_own_process_from_its_console_script(episode):
    from importlib.metadata import entry_points

    s, out = episode
    procs = s["processes"]
    stack = ("planner", "tracker", "vehicle_sim", "bridge")
    pids = {procs[n]["pid"] for n in stack}
    assert len(pids) == 4 and s["closed_loop_pid"] not in pids
    scripts = {ep.name: ep.value for ep in entry_points(group="console_scripts")}
    for name in stack:
        assert procs[name]["entry_point"] == scripts[name]
        module, func = scripts[name].split(":")
        assert f"from {module} import {func}" in " ".join(procs[name]["command"])
        assert s["exit_codes"][name] == 0, (out / "nodes" / f"{name}.log").read_text()[-2000:]
    # the tracker's own compute and the trigger-to-command latency, next to the bare echo of the same run
    lat = s["latency_ms"]
    assert lat["input_to_command"]["n"] >= s["steps"] - 2 and lat["echo_two_hop"]["n"] >= 5
    assert 0 < lat["echo_two_hop"]["p50"] <= lat["echo_two_hop"]["p99"]
    assert lat["input_to_command"]["p50"] > 0 and s["tracker_ms_p50"] > 0


def test_recording_holds_every_idc_topic_and_the_can_frames(episode):
    import can
    from mcap_ros2.reader import read_ros2_messages

    s, out = episode
    rec = out / "recording"
    ns = s["namespace"]
    counts: dict[str, int] = {}
    for m in read_ros2_messages(str(rec / "drive.mcap")):  # every message decodes by its stored schema
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
    for topic in STACK_TOPICS:
        assert counts.get(f"{ns}/{topic}", 0) >= 1, (topic, sorted(counts))
    # the first step's ego state is sometimes published before the recorder's reader has matched the bridge's
    # writer (a known gap of issue 31: the bridge cannot tell that reader from the graph yet); every later one is in
    assert counts[f"{ns}/idc/ego_state"] >= s["steps"] - 1 and counts[f"{ns}/idc/control_cmd"] >= s["steps"] - 1
    assert counts["/diagnostics"] >= s["steps"]
    frames = list(can.LogReader(str(rec / "can.blf")))
    # one CONTROL_CMD (0x100 in config/vehicle.dbc) per step from the bridge, and the car's answers
    from idc_bridge.can_interface import CanMapping, VehicleCanCodec
    from idc_planning.resources import resolve_config

    codec = VehicleCanCodec(CanMapping(), resolve_config(CanMapping().dbc_file))
    cmd_id = codec.db.get_message_by_name(codec.command_messages[0]).frame_id
    assert sum(f.arbitration_id == cmd_id for f in frames) == s["steps"]
    assert len(frames) == s["recording"]["can_frames"] > 2 * s["steps"]


def test_replay_gives_the_recorded_commands(episode):
    from idc_bridge.replay import replay

    s, out = episode
    report = replay(out / "recording")
    assert report["ok"], report["tracker"]["differences"][:3]
    assert report["tracker"]["cycles"] >= s["steps"] - 1 and report["tracker"]["max_command_diff"] <= 1e-6
    assert report["fusion"]["replayed"] and report["fusion"]["compared"] >= s["steps"] - 1  # (the first, above)
    assert report["fusion"]["max_state_diff"] <= 1e-6


def test_replay_finds_a_command_that_differs(episode, tmp_path):
    """A recording whose one command was changed after the fact: the replay names that cycle and exits 1."""
    import shutil

    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message, serialize_message
    from trajectory_msgs.msg import JointTrajectory

    from idc_bridge.recorder import McapRecording
    from idc_bridge.replay import main

    s, out = episode
    src = out / "recording"
    dst = tmp_path / "changed"
    dst.mkdir()
    shutil.copy(src / "can.blf", dst / "can.blf")
    changed_at = None
    with open(src / "drive.mcap", "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}.get("idc")
        f.seek(0)
        reader = make_reader(f)
        w = McapRecording(dst / "drive.mcap", meta)
        n_cmd = 0
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if channel.topic.endswith("/idc/control_cmd"):
                n_cmd += 1
                if n_cmd == 10:
                    msg = deserialize_message(data, JointTrajectory)
                    msg.points[0].positions[1] += 0.25
                    changed_at = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                    data = serialize_message(msg)
            w.add(channel.topic, schema.name, data, message.log_time)
        w.close()
    assert main([str(dst), "--json", str(tmp_path / "report.json")]) == 1  # exit code 1: something differs
    report = json.loads((tmp_path / "report.json").read_text())
    assert not report["ok"] and report["tracker"]["differing"] == 1
    row = report["tracker"]["differences"][0]
    assert row["stamp_s"] == pytest.approx(changed_at) and row["diff"] == pytest.approx(0.25)
    assert report["fusion"]["differing"] == 0  # the CAN log was not changed


def test_replay_of_a_folder_without_recording_says_so(tmp_path, capsys):
    from idc_bridge.replay import main

    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no recording" in err and str(tmp_path) in err
