"""``python -m idc_control.bench``'s tracker timing: the counts and the breakdown by shield outcome agree."""

import math

import numpy as np

from idc_control.bench import time_tracker
from idc_control.situation import VehicleArrays
from idc_control.tracker import load_tracker
from idc_planning.planner import pregenerated_paths
from idc_planning.resources import config_dir, resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))


def test_tracker_timing_splits_the_cycles_by_shield_outcome():
    tracker = load_tracker(config_dir() / "models" / "left.pt", SC, "left")
    tracker.set_candidates(pregenerated_paths(SC, "left"))
    path = tracker.paths[0]
    i = int(np.searchsorted(path.s, 25.0))
    heading = float(path.heading[i])
    ego = np.array([*path.xy[i], 8.0, 0.0, heading, 0.0])
    ahead = path.xy[i] + 6.0 * np.array([math.cos(heading), math.sin(heading)])
    standing = VehicleArrays(np.array([ahead[0]]), np.array([ahead[1]]), np.array([heading]), np.array([0.0]),
                             np.array([SC.routes["dl"].index]))
    lights = {"ns": "green", "ew": "red", "right": "green"}
    free = ego.copy()
    free[2] = 2.0
    states = [(free, VehicleArrays.empty(), lights)] * 3 + [(ego, standing, lights)] * 2
    out = time_tracker(tracker, states)
    counts, by = out["shield_status_counts"], out["tracker_ms_by_shield"]
    assert sum(counts.values()) == out["states"] == 5
    assert counts.get("pass") == 3 and counts.get("fallback") == 2
    assert set(by) == set(counts)
    for q in by.values():
        assert 0.0 < q["p50"] <= q["p99"] <= out["tracker_ms_max"] + 1e-9
