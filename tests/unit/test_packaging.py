"""Packaging: every package.xml declares what its code imports (by rosdep key, or names it as having none),
and requirements/ splits the pins into the car's runtime, training and development without a second rclpy."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("idc_planning", "idc_control", "idc_bridge")
#: third-party module -> its rosdep key, or None where rosdep has none (then the package.xml comment names it)
ROSDEP = {
    "numpy": "python3-numpy",
    "yaml": "python3-yaml",
    "scipy": "python3-scipy",
    "numba": "python3-numba",
    "matplotlib": "python3-matplotlib",
    "can": "python3-can",
    "cantools": "python3-cantools-pip",
    "pymap3d": "pymap3d-pip",
    "torch": None,
    "daqp": None,
    "osqp": None,
    "crccheck": None,
    "libsumo": None,
    "traci": None,
    "sumolib": None,
    "mcap": None,
    "mcap_ros2": None,
    "foxglove": None,
    "casadi": None,
    "tqdm": None,
}
#: ROS modules that are rosdep keys of their own (message packages, rclpy, launch)
ROS_MODULE = re.compile(r"^(rclpy|launch|launch_ros|ament_index_python|[a-z0-9_]+_msgs|[a-z0-9_]+_interfaces)$")


def _imports(package: str) -> set[str]:
    """Top-level modules imported anywhere in the package's code (lazy imports included)."""
    names: set[str] = set()
    for path in (ROOT / package / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def _pins(name: str) -> dict[str, str]:
    out = {}
    for line in (ROOT / "requirements" / name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-r"):
            dist, sep, version = line.partition("==")
            assert sep and version, f"requirements/{name}: {line!r} is not pinned with =="
            out[re.sub(r"[-_.]+", "-", dist).lower()] = version
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_declares_every_import_by_rosdep_key_or_names_it_as_keyless(package):
    pkg = parse_package(ROOT / package)
    pkg.validate()
    declared = {d.name for d in pkg.exec_depends}
    text = (ROOT / package / "package.xml").read_text()
    comments = " ".join(re.findall(r"<!--(.*?)-->", text, re.S))
    stdlib = set(sys.stdlib_module_names)
    for module in sorted(m for m in _imports(package) - stdlib - {package, "__future__"} if not m.startswith("_")):
        if package == "idc_control" and module == "idc_bridge":
            continue  # only its benchmark and fuzz tools drive the bridge's parts (their module docs say so)
        if module in PACKAGES:
            assert module in declared, f"{package}/package.xml: <exec_depend>{module}</exec_depend> missing"
        elif ROS_MODULE.match(module):
            assert module in declared, f"{package}/package.xml: <exec_depend>{module}</exec_depend> missing"
        else:
            assert module in ROSDEP, f"{package} imports {module}: add its rosdep key (or None) to ROSDEP here"
            key = ROSDEP[module]
            if key is not None:
                assert key in declared, f"{package}/package.xml: <exec_depend>{key}</exec_depend> missing ({module})"
            else:
                name = {"mcap_ros2": "mcap-ros2-support", "foxglove": "foxglove-sdk"}.get(module, module)
                assert name in comments, f"{package}/package.xml: {name} has no rosdep key; say so in a comment"


def test_requirements_split_car_training_dev_with_one_pin_each_and_no_ros_wheels_on_the_car():
    top = [ln.split()[1] for ln in (ROOT / "requirements.txt").read_text().splitlines() if ln.startswith("-r ")]
    assert top == ["requirements/car.txt", "requirements/training.txt", "requirements/dev.txt"]
    files = ("car.txt", "training.txt", "dev.txt", "ros-pypi.txt")
    pins = {name: _pins(name) for name in files}
    seen: dict[str, str] = {}
    for name, dists in pins.items():
        for dist in dists:
            assert dist not in seen, f"{dist} pinned in both requirements/{seen[dist]} and requirements/{name}"
            seen[dist] = name
    car = pins["car.txt"]
    assert not [d for d in car if d.startswith("ros-") or d in ("rclpy", "catkin-pkg")], (
        "the car's requirements must not bring a second rclpy: ROS comes from apt there"
    )
    for dist in ("casadi", "tensorboard", "matplotlib", "pytest", "hypothesis", "colcon-core", "foxglove-sdk"):
        assert dist not in car, f"{dist} is not part of the car's runtime"
    assert "ros-jazzy-rclpy" in pins["ros-pypi.txt"]
    assert "-r ros-pypi.txt" in (ROOT / "requirements" / "dev.txt").read_text()
    assert "-r car.txt" in (ROOT / "requirements" / "training.txt").read_text()


def test_the_nodes_run_with_the_car_requirements_alone():
    """In a fresh interpreter where every module of a distribution pinned only for training or development
    cannot be imported (as on the car), the nodes import, and so does what they load at run time (SUMO,
    checkpoints, the QP solvers, recording); optional imports of third-party packages just see it missing."""
    blocked = sorted(set(_pins("training.txt")) | set(_pins("dev.txt")))
    code = f"""
import importlib.abc, importlib.metadata as md, re, sys
blocked_dists = set({blocked!r})
norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
blocked = {{m for m, ds in md.packages_distributions().items() if all(norm(d) in blocked_dists for d in ds)}}

class Car(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ModuleNotFoundError(f"{{name}} is not on the car (requirements/training.txt or dev.txt)", name=name)
        return None

sys.meta_path.insert(0, Car())
import idc_planning.planner_node, idc_control.tracker_node, idc_bridge.bridge_node, idc_bridge.vehicle_sim_node
import idc_bridge.recorder, idc_control.shield, idc_control.checkpoint, idc_bridge.sumo_sim, idc_bridge.geodesy
import libsumo, traci, sumolib, torch, daqp, osqp, pymap3d, cantools, can, crccheck, numba, mcap, mcap_ros2.writer
print(len(blocked))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    assert int(p.stdout.split()[-1]) > 20  # matplotlib, casadi, pytest, colcon, ... were really kept out
