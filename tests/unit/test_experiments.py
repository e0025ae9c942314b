"""The experiments' report builder and box plots on hand-made evaluation outputs."""

import json
import math

import pytest

from idc_training.evaluate import aggregate
from idc_training.experiments import NOISE_PANELS, box_plot, build_report, goals, parse_levels, parse_names


def _rec(task, outcome, steps, compute, a_lon, a_lat, controller="idc", noise=0):
    passed = outcome == "passed"
    n = len(compute)
    return {
        "task": task,
        "outcome": outcome,
        "passed": passed,
        "time_to_pass_s": steps * 0.1 if passed else None,
        "junction_time_s": steps * 0.05 if passed else None,
        "collisions": int(outcome == "collision"),
        "red_light_violations": int(outcome == "red_light"),
        "steps": steps,
        "compute_ms": compute,
        "a_lon": a_lon,
        "a_x": a_lon,
        "a_lat": a_lat,
        "shield": ["pass"] * n,
        "v_lat": [0.01 * noise] * n,
        "yaw_rate": [0.1] * n,
        "steering": [0.02 * k for k in range(n)],
        "chosen": [0] * n,
        "start": [1.875, -40.0, 5.0, 0.0, 1.5708, 0.0],
        "controller": controller,
        "noise_level": noise,
        "episode": 0,
    }


def _summary(records, tasks):
    return {
        "per_task": {t: aggregate([r for r in records if r["task"] == t]) for t in tasks},
        "overall": aggregate(records),
    }


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _assert_lines(text, *lines):
    missing = [x for x in lines if x not in text]
    assert not missing, f"not in the report: {missing}"


def _meta(cmd):
    return {"command": cmd, "date": "2025-01-01 00:00 UTC", "commit": "abc1234"}


# IDC: all passed, left 7.0 +- 1.0 s; comfort 1.4 sqrt(mean(a_lon^2) + mean(a_lat^2)) = 1.4 sqrt(1 + 0) = 1.4.
IDC = [
    _rec("left", "passed", 60, [1.0, 2.0], [1.0, -1.0], [0.0, 0.0]),
    _rec("left", "passed", 80, [1.0, 2.0], [1.0, -1.0], [0.0, 0.0]),
    _rec("right", "passed", 50, [3.0, 4.0], [1.0, 1.0], [0.0, 0.0]),
]
# MPC: one collision, one red light.
MPC = [
    _rec("left", "collision", 30, [100.0, 200.0], [2.0, 2.0], [1.0, 1.0], "mpc"),
    _rec("right", "red_light", 40, [300.0, 1500.0], [0.0, 0.0], [0.0, 0.0], "mpc"),
]


def _exp2(tmp_path, idc=IDC, flow=800.0, per_task=None):
    tasks = ["left", "right"]
    s = {"idc": _summary(idc, tasks), "mpc": _summary(MPC, tasks)}
    if per_task is not None:
        for t in tasks:
            s["idc"]["per_task"][t]["episodes"] = per_task
    _write(
        tmp_path / "res" / "exp2" / "summary.json",
        {
            "meta": _meta("python -m idc_training experiment exp2 --episodes 2"),
            "scenario": "crossroad",
            "tasks": tasks,
            "controllers": ["idc", "mpc"],
            "episodes_per_task": {"idc": 2, "mpc": 1},
            "seed": 0,
            "max_steps": 600,
            "flow_veh_h_lane": flow,
            "summaries": s,
            "figure": "compute_time.png",
        },
    )
    box_plot(
        {"idc": idc, "mpc": MPC},
        [("compute_ms", "compute [ms]")],
        tmp_path / "res" / "exp2" / "compute_time.png",
        "t",
        log=True,
    )
    return s


def test_report_tables_goals_and_not_run(tmp_path):
    _exp2(tmp_path)
    out = build_report(tmp_path / "res", tmp_path / "docs" / "RESULTS.md", "python -m idc_training experiment report")
    text = out.read_text()
    # Table IV layout: a column per controller, the paper's beside it on the overall rows.
    _assert_lines(
        text,
        "| metric | scope | idc | mpc | paper IDC | paper rule-based (A* + PID) | paper model-free RL (SAC) |",
        "| time to pass [s] | left | 7.00 +- 1.00 | - |  |  |  |",
        "| collisions | overall | 0 | 1 | 0 | 0 | 31 |",
        "| red-light violations | right | 0 | 1 |  |  |  |",
        "| failures (decision > 1 s) | overall | 0 | 1 | 0 | 13 | 0 |",
        "| comfort index | overall | 1.40 | ",
        # 75 % quantile: idc [1, 1, 2, 2, 3, 4] -> 2 + 0.75; mpc [100, 200, 300, 1500] -> 300 + 0.25 * 1200
        "| compute time upper quantile [ms] | overall | 2.75 | 600.00 | 5.81 | 73.99 | 4.91 |",
    )
    # Goals: 1-2 episodes per task is short of 100; the rest are met, with the margins.
    g = {
        name: (status, detail)
        for name, status, detail in goals(json.loads((tmp_path / "res" / "exp2" / "summary.json").read_text()))
    }
    assert g["setting: >= 100 episodes per task at 800 veh/h/lane"] == (
        "not met",
        "1-2 episodes per task (left, right) at 800 veh/h/lane: 99 short",
    )
    assert g["collisions = 0"][0] == "met" and g["failures (decision > 1 s) = 0"][0] == "met"
    assert g["left turn time to pass (in the junction) <= 7.86 s"] == (
        "met",
        "3.50 s: under by 4.36 s (from the start: 7.00 s)",
    )
    assert g["comfort index <= 1.84"] == ("met", "1.40: under by 0.44 (of the commanded acceleration: 1.40)")
    assert (
        "| left turn time to pass (in the junction) <= 7.86 s | met | 3.50 s: under by 4.36 s (from the start: "
        "7.00 s) |"
    ) in text
    assert "| time in the junction [s] | left | 3.50 +- 0.50 | - |  |  |  |" in text
    assert "**Preliminary run:**" in text
    # Missing experiments: not run; the figure is copied and linked relatively.
    assert text.count("not run") >= 3
    assert "## Exp. 3: several egos driven by IDC at once (paper Exp. 3, distributed control)\n\nnot run" in text
    assert (tmp_path / "docs" / "results" / "exp2_compute_time.png").stat().st_size > 1000
    assert "](results/exp2_compute_time.png)" in text
    assert "python -m idc_training experiment exp2 --episodes 2   # 2025-01-01 00:00 UTC, commit abc1234" in text


def test_goals_not_met_and_met_setting(tmp_path):
    bad = IDC + [
        _rec("left", "collision", 20, [1200.0, 1.0], [3.0, 3.0], [3.0, 3.0]),
        {**_rec("left", "passed", 200, [1.0, 1.0], [0.0, 0.0], [0.0, 0.0]), "junction_time_s": 20.0},
    ]
    _exp2(tmp_path, idc=bad, per_task=100)
    summary = json.loads((tmp_path / "res" / "exp2" / "summary.json").read_text())
    g = {name: (status, detail) for name, status, detail in goals(summary)}
    assert g["setting: >= 100 episodes per task at 800 veh/h/lane"][0] == "not met"  # no straight task
    assert g["collisions = 0"] == ("not met", "1: missed by 1")
    assert g["failures (decision > 1 s) = 0"] == ("not met", "1: missed by 1")
    left = (6.0 + 8.0 + 20.0) / 3
    box = (3.0 + 4.0 + 20.0) / 3
    assert g["left turn time to pass (in the junction) <= 7.86 s"] == (
        "not met",
        f"{box:.2f} s: over by {box - 7.86:.2f} s (from the start: {left:.2f} s)",
    )
    ci = 1.4 * math.sqrt((2 + 2 + 2 + 18 + 0) / 10 + 18 / 10)
    assert g["comfort index <= 1.84"] == (
        "not met",
        f"{ci:.2f}: over by {ci - 1.84:.2f} (of the commanded acceleration: {ci:.2f})",
    )
    assert all(status == "not run" for _, status, _ in goals(None))


def test_report_with_all_experiments(tmp_path):
    res = tmp_path / "res"
    _exp2(tmp_path)
    rec = {
        c: _rec("left", "timeout", 2, ms, [0.5, 0.5], [0.0, 0.0], c)
        for c, ms in (("idc", [1.0, 3.0]), ("mpc", [100.0, 300.0]))
    }
    box_plot({"idc": [rec["idc"]]}, [("steering", "s")], res / "exp1" / "exp1.png", "t")
    _write(
        res / "exp1" / "exp1.json",
        {
            "meta": _meta("python -m idc_training experiment exp1"),
            "task": "left",
            "seed": 3,
            "max_steps": 200,
            "same_start": True,
            "path_agreement": 0.5,
            "common_steps": 2,
            "figure": "exp1.png",
            "controllers": {
                c: {
                    "outcome": "timeout",
                    "steps": 2,
                    "compute_ms_mean": r["compute_ms"][1] / 1.5,
                    "compute_ms_p50": 2.0,
                    "compute_ms_upper_quantile": 2.5,
                    "compute_ms_p99": 2.98,
                    "compute_ms_max": 3.0,
                    "compute_ms_std": 1.0,
                }
                for c, r in rec.items()
            },
        },
    )
    levels = {
        L: [_rec("left", "passed" if L < 2 else "collision", 70, [1.0], [0.1 * L], [0.0], noise=L)] for L in range(3)
    }
    box_plot({f"level {L}": r for L, r in levels.items()}, NOISE_PANELS, res / "noise" / "noise_boxes.png", "t")
    _write(
        res / "noise" / "summary.json",
        {
            "meta": _meta("python -m idc_training experiment noise"),
            "task": "left",
            "episodes": 1,
            "levels": {str(L): aggregate(r) for L, r in levels.items()},
            "figure": "noise_boxes.png",
        },
    )
    _write(res / "exp3" / "summary.json", {"episodes": 4, "success_rate": 0.75, "collisions_among_egos": 1})
    text = build_report(res, tmp_path / "RESULTS.md").read_text()
    _assert_lines(
        text,
        "Same path chosen in 50 % of the 2 common steps.",
        "| mpc | timeout | 2 | 200.00 | 2.00 | 2.50 | 2.98 | 3.00 | 1.00 |",
        "| 1 | 0.017 | 0.017 | 0.05 | 1.4 | 1 | 1.00 | 0 | 0 | 0 | 7.00 +- 0.00 | passed 1 |",
        "| 2 | 0.033 | 0.033 | 0.10 | 2.8 | 1 | 0.00 | 1 | 0 | 0 | - | collision 1 |",
        "| episodes | egos per episode | success rate | collisions among egos | collisions with traffic |",
        "| 4 | - | 0.75 | 1 | - |",
    )
    assert "not run" not in text
    for name in ("exp1.png", "exp2_compute_time.png", "noise_boxes.png"):
        assert f"](results/{name})" in text and (tmp_path / "results" / name).exists()


def test_box_plot_writes_png(tmp_path):
    groups = {
        f"level {L}": [_rec("left", "passed", 10, [1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [0.0] * 3, noise=L)]
        for L in range(7)
    }
    groups["empty"] = []
    out = box_plot(groups, NOISE_PANELS, tmp_path / "boxes.png", "four panels")
    assert out.stat().st_size > 5000 and out.read_bytes()[:4] == b"\x89PNG"


def test_argument_parsing():
    assert parse_levels("0-6") == tuple(range(7))
    assert parse_levels("5,0-2") == (0, 1, 2, 5)
    for bad in ("7", "0-7", "1,1", "a", "", "3-1"):
        with pytest.raises(ValueError, match="--levels"):
            parse_levels(bad)
    assert parse_names("idc, mpc", "--controllers") == ("idc", "mpc")
    with pytest.raises(ValueError, match="unknown"):
        parse_names("left,up", "--tasks", ("left", "straight", "right"))
    with pytest.raises(ValueError, match="repeated"):
        parse_names("idc,idc", "--controllers")


def test_exp3_reads_its_tracker_parameters_and_refuses_a_bad_key_before_sumo_starts(tmp_path):
    """``experiment exp3 --tracker-params F``: the egos' trackers use F (as ``evaluate``'s); a bad key in F is
    refused by name before any SUMO runs (nothing is written)."""
    import argparse

    from idc_training.experiments import add_exp3_arguments, run_exp3

    p = argparse.ArgumentParser()
    add_exp3_arguments(p)
    bad = tmp_path / "tracker.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    shield:\n      stepz: 3\n")
    args = p.parse_args(["--episodes", "1", "--tracker-params", str(bad), "--out", str(tmp_path / "x3")])
    with pytest.raises(ValueError, match="shield.stepz: unknown key"):
        run_exp3(args)
    assert not (tmp_path / "x3" / "summary.json").exists()
