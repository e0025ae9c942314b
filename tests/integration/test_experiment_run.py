"""The experiment commands end to end on a few short SUMO episodes, then the report of their outputs."""

import json

import pytest

from idc_training.cli import main

pytestmark = pytest.mark.slow


def test_experiments_and_report(tmp_path):
    res = tmp_path / "results"
    assert main(["experiment", "exp1", "--task", "right", "--max-steps", "10", "--out", str(res / "exp1")]) == 0
    assert (
        main(
            [
                "experiment",
                "exp2",
                "--controllers",
                "idc",
                "--tasks",
                "right",
                "--episodes",
                "1",
                "--max-steps",
                "15",
                "--out",
                str(res / "exp2"),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "experiment",
                "noise",
                "--task",
                "right",
                "--episodes",
                "1",
                "--levels",
                "0,6",
                "--max-steps",
                "15",
                "--out",
                str(res / "noise"),
            ]
        )
        == 0
    )
    assert main(["experiment", "report", "--results", str(res), "--out", str(tmp_path / "docs" / "RESULTS.md")]) == 0
    e1 = json.loads((res / "exp1" / "exp1.json").read_text())
    assert e1["same_start"] and e1["common_steps"] >= 1 and set(e1["controllers"]) == {"idc", "mpc"}
    e2 = json.loads((res / "exp2" / "summary.json").read_text())
    assert e2["summaries"]["idc"]["overall"]["episodes"] == 1
    assert set(json.loads((res / "noise" / "summary.json").read_text())["levels"]) == {"0", "6"}
    text = (tmp_path / "docs" / "RESULTS.md").read_text()
    assert "**Preliminary run:**" in text and "| collisions | right |" in text and "| 6 | 0.102 |" in text
    for name in ("exp1.png", "exp2_compute_time.png", "noise_boxes.png"):
        assert (tmp_path / "docs" / "results" / name).stat().st_size > 1000
