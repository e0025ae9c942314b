"""Closed-loop rates over training wall time: what the plot reads, and what it refuses."""

import json

import matplotlib.image
import pytest

from idc_training.plots import plot_closed_loop


def _evaluation(folder, minutes, iteration, outcomes, models=True):
    folder.mkdir()
    summary = {
        "controller": "idc-noshield",
        "seed": 0,
        "per_task": {"left": {"episodes": sum(outcomes.values()), "outcomes": outcomes}},
    }
    if models:
        summary["models"] = {
            "left": {
                "checkpoint": f"snapshots/model_{iteration:06d}.pt",
                "iteration": iteration,
                "wall_time_s": minutes * 60.0,
            }
        }
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def test_closed_loop_plot_of_snapshot_evaluations_and_refusals(tmp_path):
    late = _evaluation(tmp_path / "late", 60.0, 18997, {"passed": 99, "collision": 1})
    early = _evaluation(tmp_path / "early", 10.0, 2000, {"passed": 20, "collision": 40, "off_road": 40})
    out = plot_closed_loop([late, early], tmp_path / "closed_loop.png")
    assert matplotlib.image.imread(out).shape[0] > 100  # a real PNG
    bare = _evaluation(tmp_path / "bare", 30.0, 8000, {"passed": 10}, models=False)
    with pytest.raises(ValueError, match=r"bare/summary.json.*models\.left\.wall_time_s"):
        plot_closed_loop([late, bare], tmp_path / "x.png")
    with pytest.raises(FileNotFoundError, match="not an evaluate folder"):
        plot_closed_loop([tmp_path / "missing"], tmp_path / "x.png")
