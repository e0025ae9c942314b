"""The simulation's process layout (closed loop and idc_sim.launch.py) and both launch descriptions."""

import importlib.util
import sys
from pathlib import Path

import pytest
import yaml

from idc_bridge.closed_loop import STACK, NodeProcess, nested, sim_nodes, write_overrides

LAUNCH = Path(__file__).resolve().parents[2] / "idc_bridge" / "launch"


def test_each_node_is_its_packages_console_script_in_lock_step():
    specs = sim_nodes(task="right", seed=5, max_steps=80, can_interface="socketcand", can_channel="vcan_x")
    assert [s.name for s in specs] == list(STACK) and specs[-1].name == "bridge"  # the bridge starts the loop
    setup = {s.package: (Path(__file__).resolve().parents[2] / s.package / "setup.py").read_text() for s in specs}
    for s in specs:
        module, func = s.entry_point().split(":")
        assert f'"{s.executable} = {module}:{func}"' in setup[s.package]  # what ros2 run starts
        assert s.overrides["task"] == "right"
    by = {s.name: s.overrides for s in specs}
    assert by["bridge"]["mode"] == "simulation" and by["bridge"]["sumo_seed"] == 5 and by["bridge"]["max_steps"] == 80
    assert by["planner"]["use_sim_time"] and by["tracker"]["use_sim_time"]
    for n in ("bridge", "vehicle_sim"):  # the same bus
        assert (by[n]["can.interface"], by[n]["can.channel"]) == ("socketcand", "vcan_x")


def test_command_runs_the_entry_point_with_ros_arguments(tmp_path):
    spec = sim_nodes()[1]
    files = [Path("/a/tracker.yaml"), write_overrides(tmp_path / "o.yaml", {"can.channel": "v", "task": "left"})]
    cmd = spec.command("/sim1", files)
    assert cmd[0] == sys.executable and "from idc_control.tracker_node import main" in cmd[2]
    i = cmd.index("--ros-args")
    assert cmd[i + 1 :] == [
        "-r",
        "__node:=tracker",
        "-r",
        "__ns:=/sim1",
        "--params-file",
        "/a/tracker.yaml",
        "--params-file",
        str(files[1]),
    ]
    assert yaml.safe_load(files[1].read_text()) == {
        "/**": {"ros__parameters": {"can": {"channel": "v"}, "task": "left"}}
    }
    assert nested({"a.b.c": 1, "a.d": 2, "e": 3}) == {"a": {"b": {"c": 1}, "d": 2}, "e": 3}
    with pytest.raises(LookupError, match="no console script 'nope'"):
        NodeProcess("x", "idc_bridge", "nope", "bridge.yaml").entry_point()


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name.replace(".", "_"), LAUNCH / name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    "name, nodes",
    [
        ("idc_car.launch.py", ["planner", "tracker", "bridge", "recorder"]),
        ("idc_sim.launch.py", ["recorder", "planner", "tracker", "vehicle_sim"]),
    ],
)
def test_launch_descriptions_build_with_their_arguments(name, nodes):
    pytest.importorskip("launch")
    pytest.importorskip("launch_ros")
    from launch import LaunchContext
    from launch.actions import DeclareLaunchArgument, TimerAction
    from launch_ros.actions import Node

    mod = _load(name)
    ld = mod.generate_launch_description()
    args = {a.name for a in ld.entities if isinstance(a, DeclareLaunchArgument)}
    assert {"namespace", "params_file", "task", "can_interface", "can_channel", "record"} <= set(args)
    context = LaunchContext()
    context.launch_configurations.update({n: d for n, d, _ in mod.ARGUMENTS})
    context.launch_configurations.update({"namespace": "car7", "task": "right"})
    actions = mod._actions(context)
    started = [a for a in actions if isinstance(a, Node)]
    assert [a.node_executable for a in started] == nodes
    if name == "idc_sim.launch.py":  # the bridge after the others, the CAN hub with them
        timers = [a for a in actions if isinstance(a, TimerAction)]
        assert [e.node_executable for t in timers for e in t.describe_sub_entities()] == ["bridge"]
        assert [type(a).__name__ for a in actions].count("ExecuteProcess") == 1  # the hub (socketcand default)


def test_closed_loop_refuses_an_unknown_task_before_starting_anything(tmp_path, capsys):
    from idc_bridge.closed_loop import main

    assert main(["--task", "nope", "--out", str(tmp_path), "--no-animation"]) == 1
    assert "unknown task 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "nodes").exists()  # no process was started
