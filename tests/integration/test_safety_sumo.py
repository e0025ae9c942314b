"""The safety suite's scripted standing car against a real stopped SUMO vehicle at the same pose."""

from __future__ import annotations

import pytest

from idc_training.safety import SUMO_STOP_TOLERANCE_M, default_tracker_params, run_sumo_check


@pytest.mark.slow
def test_scripted_ccrs_agrees_with_a_stopped_sumo_vehicle():
    check = run_sumo_check("scenarios/crossroad.yaml", "left", "idc", default_tracker_params())
    assert len(check["cases"]) == 4
    for case in check["cases"]:
        assert case["sumo_vehicles"] == ["stopped"]  # the threat came from SUMO's own vehicle list
        assert case["sumo_car_moved_m"] < 0.01
        assert case["scripted"]["collision"] == case["sumo"]["collision"]
        assert abs(case["scripted"]["final_s_m"] - case["sumo"]["final_s_m"]) <= SUMO_STOP_TOLERANCE_M
    assert check["agree"]
