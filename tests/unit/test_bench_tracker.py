"""``python -m idc_control.bench``'s tracker timing: the counts and the breakdown by shield outcome agree."""

import math

import numpy as np
import pytest

from idc_control.bench import StatesFileError, load_states, main, save_states, time_gc_policies, time_tracker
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
    standing = VehicleArrays(
        np.array([ahead[0]]),
        np.array([ahead[1]]),
        np.array([heading]),
        np.array([0.0]),
        np.array([SC.routes["dl"].index]),
    )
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


def _states():
    """Two cycles of (ego, vehicles, lights) with every field the tracker reads."""
    v = VehicleArrays(
        np.array([1.0, 2.0]),
        np.array([3.0, 4.0]),
        np.array([0.1, -0.2]),
        np.array([5.0, 0.0]),
        np.array([0, 7]),
        np.array([4.8, 5.0]),
        np.array([1.8, 2.0]),
        ["a", "b"],
    )
    return [
        (np.arange(6.0), v, {"ns": "green", "ew": "red", "right": "yellow"}),
        (np.arange(6.0) + 1, VehicleArrays.empty(), {"ns": "red", "ew": "green"}),
    ]


def test_states_file_round_trip_keeps_every_field(tmp_path):
    path = tmp_path / "states.npz"
    save_states(path, _states(), {"task": "left"})
    states, meta = load_states(path)
    assert meta["task"] == "left" and len(states) == 2
    for (e0, v0, l0), (e1, v1, l1) in zip(_states(), states):
        np.testing.assert_array_equal(e0, e1)
        assert l0 == l1
        for f in ("x", "y", "heading", "speed", "route", "length", "width"):
            np.testing.assert_array_equal(getattr(v0, f), getattr(v1, f))
        assert v1.route.dtype == np.int64


class _RunsCode:
    """Unpickling this creates ``marker``: a states file that runs code when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_bad_or_foreign_states_file_gets_one_line_naming_it_and_runs_nothing(tmp_path):
    import pickle

    marker = tmp_path / "code_ran"
    bad = {"pickle.npz": pickle.dumps([_RunsCode(marker)]), "text.npz": b"not numpy at all\n"}
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
    np.save(tmp_path / "single.npy", np.zeros(3))
    np.savez(tmp_path / "foreign.npz", weights=np.zeros(3))
    save_states(tmp_path / "cut.npz", _states())
    with np.load(tmp_path / "cut.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["vehicle_offset"] = np.array([0, 5, 2])  # offsets past the vehicles recorded
    np.savez(tmp_path / "cut.npz", **arrays)
    arrays["meta"] = np.array('{"format": "something else"}')
    np.savez(tmp_path / "other_format.npz", **arrays)
    for name in ("pickle.npz", "text.npz", "single.npy", "foreign.npz", "cut.npz", "other_format.npz"):
        with pytest.raises(StatesFileError) as e:
            load_states(tmp_path / name)
        msg = str(e.value)
        assert msg.startswith(str(tmp_path / name)) and "\n" not in msg, msg
    assert not marker.exists()


def test_bench_refuses_a_bad_states_file_in_one_line(tmp_path, capsys):
    path = tmp_path / "old.pkl"
    path.write_bytes(b"\x80\x04K\x01.")  # a pickle of the old format
    rc = main(
        [
            "--states-file",
            str(path),
            "--states",
            "5",
            "--cycles",
            "5",
            "--mpc-states",
            "0",
            "--ros-seconds",
            "0",
            "--no-compare-solver",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [err[0]] and err[0].startswith(f"error: {path}: ")


def test_cycles_repeat_the_states_and_report_the_tail_and_the_worst_cycle():
    tracker = load_tracker(config_dir() / "models" / "left.pt", SC, "left")
    tracker.set_candidates(pregenerated_paths(SC, "left"))
    path = tracker.paths[0]
    i = int(np.searchsorted(path.s, 20.0))
    ego = np.array([*path.xy[i], 5.0, 0.0, float(path.heading[i]), 0.0])
    lights = {"ns": "green", "ew": "red", "right": "green"}
    states = [(ego, VehicleArrays.empty(), lights), (ego + [0.5, 0, 0, 0, 0, 0], VehicleArrays.empty(), lights)]
    out = time_tracker(tracker, states, cycles=7)
    assert out["cycles"] == 7 and out["states"] == 2 and sum(out["shield_status_counts"].values()) == 7
    for pre in ("tracker_ms", "tracker_cpu_ms"):
        q = [out[f"{pre}_{k}"] for k in ("p50", "p99", "p99_9", "p99_99", "max")]
        assert q == sorted(q) and q[0] > 0
    w = out["worst_cycle"]
    assert w["wall_ms"] == out["tracker_ms_max"] and w["state"] == w["cycle"] % 2


def test_gc_policy_keeps_collections_out_of_the_cycles():
    """With a collection due at every allocation, Python's automatic collector runs inside every cycle; under
    GcPolicy none starts inside one, and the collections run between cycles."""
    import gc

    tracker = load_tracker(config_dir() / "models" / "left.pt", SC, "left")
    tracker.set_candidates(pregenerated_paths(SC, "left"))
    path = tracker.paths[0]
    ego = np.array([*path.xy[10], 3.0, 0.0, float(path.heading[10]), 0.0])
    states = [(ego, VehicleArrays.empty(), {"ns": "green", "ew": "red", "right": "green"})]
    threshold = gc.get_threshold()
    gc.set_threshold(1, 1, 1)
    try:
        out = time_gc_policies(tracker, states, 20, ("off", "on"), progress=False, load_objects=10)
    finally:
        gc.set_threshold(*threshold)
    assert out["off"]["gc_collections_inside_cycles"] >= 20
    assert out["on"]["gc_collections_inside_cycles"] == 0
    assert sum(out["on"]["gc_collections_by_generation"]) >= 20  # ... they ran between the cycles
    assert gc.isenabled() and gc.get_freeze_count() == 0  # both policies undone
