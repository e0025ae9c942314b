"""Timing of path queries: a batch of positions and a single position against a long path."""

from __future__ import annotations

import time

import numpy as np

from .planner import PlannerSettings, pregenerated_paths
from .resources import DEFAULT_SCENARIO, resolve_config
from .scenario import load_scenario


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    a = np.asarray(samples_s) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def run_benchmark(points: int = 3000, batch: int = 1024, repeats: int = 300, seed: int = 0) -> dict:
    """Median and p99 time [ms] of ``Path.query`` on ``batch`` positions and on one position.

    The path is the crossroad's first left-turn candidate resampled to ``points`` points; positions are
    path points displaced by N(0, 2 m) noise, as states around a path are in training.
    """
    scenario = load_scenario(resolve_config(DEFAULT_SCENARIO))
    path = pregenerated_paths(scenario, "left", PlannerSettings())[0].resample(points)
    rng = np.random.default_rng(seed)
    pts = path.xy[rng.integers(0, path.n, size=(repeats, batch))] + rng.normal(0.0, 2.0, (repeats, batch, 2))
    path.query(pts[0])  # build the k-d tree outside the timing
    batch_t, single_t = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        path.query(pts[r])
        batch_t.append(time.perf_counter() - t0)
    for r in range(repeats):
        for b in range(10):
            t0 = time.perf_counter()
            path.query(pts[r, b])
            single_t.append(time.perf_counter() - t0)
    b50, b99 = _percentiles(batch_t)
    s50, s99 = _percentiles(single_t)
    return {
        "path_points": path.n,
        "batch_size": batch,
        "batch_query_ms_p50": round(b50, 4),
        "batch_query_ms_p99": round(b99, 4),
        "single_query_us_p50": round(s50 * 1e3, 2),
        "single_query_us_p99": round(s99 * 1e3, 2),
        "goal_batch_ms": 2.0,
        "goal_single_us": 50.0,
    }
