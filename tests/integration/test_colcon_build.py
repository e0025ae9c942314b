"""``colcon build`` gives the ``ros2 run`` layout, and the installed ``planner`` runs from the install alone."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from conftest import REPO

pytestmark = pytest.mark.slow

PACKAGES = ("idc_planning", "idc_control", "idc_bridge")


def _venv_bin() -> Path:
    return Path(sys.executable).parent


def _colcon() -> str:
    exe = shutil.which("colcon", path=str(_venv_bin())) or shutil.which("colcon")
    if exe is None:
        pytest.skip("colcon is not installed (pip install colcon-common-extensions)")
    return exe


@pytest.fixture(scope="module")
def install(tmp_path_factory) -> Path:
    """Build the ROS packages of the repository into a fresh workspace under tmp; return its install/."""
    ws = tmp_path_factory.mktemp("colcon_ws")
    env = dict(os.environ)
    # colcon runs setup.py with the Python it finds first on PATH: make it the venv's
    env["PATH"] = f"{_venv_bin()}{os.pathsep}{env.get('PATH', '')}"
    cmd = [
        _colcon(),
        "--log-base",
        str(ws / "log"),
        "build",
        "--base-paths",
        str(REPO),
        "--build-base",
        str(ws / "build"),
        "--install-base",
        str(ws / "install"),
        "--packages-select",
        *PACKAGES,
        "--event-handlers",
        "console_direct-",
    ]
    proc = subprocess.run(cmd, cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    for pkg in PACKAGES:
        assert f"Finished <<< {pkg}" in proc.stdout, proc.stdout
    return ws / "install"


def test_ros2_run_layout(install):
    exe = install / "idc_planning" / "lib" / "idc_planning" / "planner"
    assert exe.is_file(), sorted(str(p.relative_to(install)) for p in (install / "idc_planning").rglob("*"))[:50]
    assert os.access(exe, os.X_OK)
    share = install / "idc_planning" / "share"
    assert (share / "idc_planning" / "package.xml").is_file()
    assert (share / "ament_index" / "resource_index" / "packages" / "idc_planning").is_file()
    config = share / "idc_planning" / "config"
    for rel in ("scenarios/crossroad.yaml", "scenarios/testroad.yaml", "planner.yaml"):
        assert (config / rel).is_file(), rel
        assert (config / rel).read_bytes() == (REPO / "config" / rel).read_bytes(), rel
    # the package itself is installed (not only linked to the source tree)
    python = f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = install / "idc_planning" / "lib" / python / "site-packages"
    assert (site / "idc_planning" / "planner_node.py").is_file()
    for pkg in ("idc_control", "idc_bridge"):
        assert (install / pkg / "share" / pkg / "package.xml").is_file()
    for pkg, exe in (("idc_control", "tracker"), ("idc_bridge", "bridge"), ("idc_bridge", "vehicle_sim")):
        path = install / pkg / "lib" / pkg / exe
        assert path.is_file() and os.access(path, os.X_OK), f"ros2 run {pkg} {exe} would not find {path}"
    assert (install / "idc_bridge" / "share" / "idc_bridge" / "launch" / "idc_car.launch.py").is_file()
    # each package installs its own part of config/ under share/<package>/config, and only that
    for pkg, rels, not_there in (
        ("idc_planning", ("scenarios/crossroad.yaml", "planner.yaml"), ("tracker.yaml", "bridge.yaml")),
        ("idc_control", ("tracker.yaml", "models/left.pt", "models/MANIFEST.sha256"), ("bridge.yaml",)),
        (
            "idc_bridge",
            ("bridge.yaml", "vehicle_sim.yaml", "vehicle.dbc", "security/idc_policy.xml"),
            ("tracker.yaml", "scenarios/crossroad.yaml"),
        ),
    ):
        own = install / pkg / "share" / pkg / "config"
        for rel in rels:
            assert (own / rel).is_file(), f"{pkg}: {rel}"
            assert (own / rel).read_bytes() == (REPO / "config" / rel).read_bytes(), rel
        for rel in not_there:
            assert not (own / rel).exists(), f"{pkg} installs {rel}, which is another package's"
        assert (install / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()


def test_installed_packages_resolve_each_config_from_its_own_share(install, tmp_path):
    script = (
        f'source {install / "setup.bash"} && exec {sys.executable} -c "'
        "from idc_planning.resources import config_dir, resolve_config; "
        "print(resolve_config('vehicle.dbc')); print(resolve_config('tracker.yaml')); "
        "print(resolve_config('crossroad')); print(config_dir('idc_control') / 'models')\""
    )
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    p = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    dbc, tracker, scenario, models = p.stdout.split()
    assert dbc == str(install / "idc_bridge" / "share" / "idc_bridge" / "config" / "vehicle.dbc")
    assert tracker == str(install / "idc_control" / "share" / "idc_control" / "config" / "tracker.yaml")
    assert scenario == str(
        install / "idc_planning" / "share" / "idc_planning" / "config" / "scenarios" / "crossroad.yaml"
    )
    assert models == str(install / "idc_control" / "share" / "idc_control" / "config" / "models")


def test_installed_planner_runs_from_the_install(install, tmp_path):
    exe = install / "idc_planning" / "lib" / "idc_planning" / "planner"
    log = tmp_path / "planner.log"
    namespace = f"/idc_colcon_{os.getpid()}_{uuid.uuid4().hex[:6]}"  # keep off the real /idc topics
    script = f"source {install / 'setup.bash'} && exec {exe} --ros-args -r __ns:={namespace} -p task:=left"
    env = dict(os.environ)
    env["PATH"] = f"{_venv_bin()}{os.pathsep}{env.get('PATH', '')}"
    env.pop("PYTHONPATH", None)  # only what the install's setup.bash provides
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_LOGGING_BUFFERED_STREAM"] = "0"
    run_dir = tmp_path / "elsewhere"  # not the repository: the config must come from the install's share
    run_dir.mkdir()
    with open(log, "w") as out:
        proc = subprocess.Popen(
            ["bash", "-c", script], cwd=run_dir, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 30.0  # a loaded host starts Python and rclpy slowly
        while (
            "planner: scenario crossroad" not in log.read_text() and proc.poll() is None and time.monotonic() < deadline
        ):
            time.sleep(0.2)
        text = log.read_text()
        assert proc.poll() is None, f"planner exited with {proc.returncode}:\n{text}"
        assert "planner: scenario crossroad" in text, text
        shared = install / "idc_planning" / "share" / "idc_planning" / "config" / "scenarios" / "crossroad.yaml"
        assert f"({shared})" in text, text  # resolved through the ament index, not the source tree
        assert "task left" in text and "mode pregenerated" in text
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # the process we started (bash exec'ed into the planner)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
    text = log.read_text()
    assert proc.returncode == 0, f"planner did not stop cleanly on SIGINT (rc {proc.returncode}):\n{text}"
    assert "Traceback" not in text, text
