"""Offline readers of ROS parameter files (``/**`` sections) and header stamps judged against a clock."""

from __future__ import annotations

import pytest

from idc_planning.settings import SettingsError, node_parameters
from idc_planning.stamps import NS_PER_S, describe_stamp, stamp_problem

NOW = 1_766_322_000 * NS_PER_S  # 2025-12-21T13:00:00Z


def test_wildcard_and_named_sections_merge_in_file_order():
    data = {
        "/**": {"ros__parameters": {"task": "left", "shield": {"steps": 10, "distance_m": 3.0}}},
        "bridge": {"ros__parameters": {"mode": "car"}},  # another node's section: skipped
        "tracker": {"ros__parameters": {"shield": {"steps": 7}}},
    }
    assert node_parameters(data, "tracker") == {"task": "left", "shield": {"steps": 7, "distance_m": 3.0}}
    assert node_parameters(data, "planner") == {"task": "left", "shield": {"steps": 10, "distance_m": 3.0}}
    assert data["/**"]["ros__parameters"]["shield"]["steps"] == 10  # the file's mapping is not modified
    for key in ("**", "/tracker", "/**/tracker"):
        assert node_parameters({key: {"ros__parameters": {"task": "right"}}}, "tracker") == {"task": "right"}


def test_bare_mapping_is_returned_and_a_file_without_the_node_is_refused():
    assert node_parameters({"hysteresis": 0.2}, "tracker") == {"hysteresis": 0.2}
    with pytest.raises(SettingsError, match="bridge.yaml: <root>: no section for node 'tracker'"):
        node_parameters({"bridge": {"ros__parameters": {"mode": "car"}}}, "tracker", source="bridge.yaml")
    with pytest.raises(SettingsError, match=r"/\*\*.ros__parameters: expected a mapping"):
        node_parameters({"/**": {"ros__parameters": [1, 2]}}, "tracker")
    assert node_parameters({"/**": {"ros__parameters": None}}, "tracker") == {}


def test_shipped_files_use_the_wildcard_and_load(repo_root):
    """The nodes read these files under any namespace (tests/node/test_param_attacks.py starts them so)."""
    from idc_control.tracker import TrackerSettings, load_tracker_settings
    from idc_planning.settings import load_yaml

    for name in ("tracker.yaml", "planner.yaml"):
        assert list(load_yaml(repo_root / "config" / name)) == ["/**"], name
    shipped = load_tracker_settings(repo_root / "config" / "tracker.yaml")
    # no file means the built-in settings, and they are the shipped file's: evaluate and exp3 without
    # --tracker-params run what the car runs
    assert load_tracker_settings(None) == TrackerSettings() == shipped


def test_tracker_loader_reads_the_wildcard_section(tmp_path):
    from idc_control.tracker import load_tracker_settings

    f = tmp_path / "t.yaml"
    f.write_text("/**:\n  ros__parameters:\n    future_stamp_tolerance_s: 0.2\n    shield:\n      steps: 7\n")
    assert load_tracker_settings(f).shield.steps == 7
    f.write_text("/**:\n  ros__parameters:\n    shield:\n      stepz: 7\n")
    with pytest.raises(SettingsError, match="shield.stepz: unknown key"):
        load_tracker_settings(f)


@pytest.mark.parametrize(
    "stamp, expected",
    [
        (0, "ego stamp 0.000 s (1970-01-01T00:00:00.000Z) is 1766322000.000 s old (timeout 0.300 s)"),
        (NOW - 3600 * NS_PER_S, "is 3600.000 s old (timeout 0.300 s)"),
        (NOW + 3600 * NS_PER_S, "(2025-12-21T14:00:00.000Z) is 3600.000 s ahead of the clock (tolerance 0.100 s)"),
        (NOW - 301_000_000, "is 0.301 s old"),
        (NOW + 101_000_000, "is 0.101 s ahead"),
    ],
)
def test_bad_stamps_are_named(stamp, expected):
    problem = stamp_problem("ego", stamp, NOW, 0.3, 0.1)
    assert problem is not None and expected in problem and problem.startswith("ego stamp ")


@pytest.mark.parametrize("offset_ns", [0, -300_000_000, 100_000_000, 50_000_000, -1])
def test_good_stamps_pass(offset_ns):
    assert stamp_problem("ego", NOW + offset_ns, NOW, 0.3, 0.1) is None


def test_latched_inputs_have_no_age_limit_but_no_future():
    assert stamp_problem("paths", 0, NOW, None, 0.1) is None
    assert "ahead of the clock" in stamp_problem("paths", NOW + NS_PER_S, NOW, None, 0.1)


def test_describe_stamp_out_of_calendar_range():
    assert describe_stamp(10**30) == f"{10**30 / NS_PER_S:.3f} s"
