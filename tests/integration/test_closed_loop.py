"""One complete closed-loop episode through all four ROS 2 nodes (planner, tracker, bridge, vehicle_sim)."""

import json

import numpy as np
import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_episode_through_all_nodes(tmp_path, monkeypatch):
    from idc_bridge.closed_loop import run

    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    s = run(task="left", out=str(tmp_path), seed=3, start_before_stop_m=30.0, start_speed_mps=4.0,
            animation=False, max_steps=40, timeout_s=240)
    assert s["through"] == "ROS 2 nodes"
    assert s["outcome"] in {"passed", "collision", "off_road", "red_light", "timeout"}
    assert s["bridge"]["steps"] == s["steps"] and 1 <= s["steps"] <= 40
    log = json.loads((tmp_path / "episode.json").read_text())
    ego = np.asarray(log["ego"])
    cmd = np.asarray(log["command"])
    # the car moved under the tracker's commands, all of which were finite and inside the limits
    assert len(ego) >= min(s["steps"], 10) and np.all(np.isfinite(cmd))
    assert np.all(np.abs(cmd[:, 0]) <= 0.4 + 1e-9) and np.all((cmd[:, 1] >= -3.0 - 1e-9) & (cmd[:, 1] <= 1.5 + 1e-9))
    assert ego[-1, 1] > ego[0, 1]  # it drove north from its start on the south arm (or stayed and braked)
    assert s["tracker_ms_p99"] is not None and (tmp_path / "summary.json").exists()
    assert (tmp_path / "episode.png").stat().st_size > 10_000
