"""evaluate --resume adds episodes to a folder, each with its clairvoyant bound; --render draws one again."""

from __future__ import annotations

import json

import pytest

from idc_training.cli import main
from idc_training.evaluate import evaluate, read_episodes

pytestmark = pytest.mark.slow

SC = "scenarios/crossroad.yaml"
RUN = dict(max_steps=120, progress=False)  # the rule baseline passes the right turn in about 11 s


def test_resume_adds_the_missing_episodes_and_refuses_other_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "ev"
    with pytest.raises(ValueError, match="no evaluation there to resume"):
        evaluate(SC, ["right"], "rule", 1, 3, out, resume=True, **RUN)
    evaluate(SC, ["right"], "rule", 1, 3, out, **RUN)
    first = read_episodes(out)
    assert [r["episode"] for r in first] == [0]
    bound = first[0]["clairvoyant_s"]
    assert bound is not None and 5.0 < bound <= 12.0
    assert json.loads((out / "evaluation.json").read_text())["tasks"] == ["right"]

    # a run cut off while writing leaves half a line: dropped, and its episode run again
    with (out / "episodes.jsonl").open("a") as f:
        f.write('{"task": "right", "episode": 1, "outc')
    s = evaluate(SC, ["right"], "rule", 2, 3, out, resume=True, **RUN)
    recs = read_episodes(out)
    assert [r["episode"] for r in recs] == [0, 1]
    assert recs[0] == first[0]  # the folder's episode is kept as it was, not run again
    assert recs[1]["clairvoyant_s"] is not None
    assert s["per_task"]["right"]["episodes"] == 2
    ratio = [r["time_to_pass_s"] / r["clairvoyant_s"] for r in recs if r["passed"]]
    if ratio:
        assert s["per_task"]["right"]["time_to_pass_over_bound_mean"] == pytest.approx(sum(ratio) / len(ratio))
    assert "| time to pass / clairvoyant bound |" in (out / "table.md").read_text()

    # a record without a bound (written before bounds) gets it on resume, the same number
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    for k in ("clairvoyant_s", "clairvoyant_path"):
        lines[0].pop(k)
    (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    evaluate(SC, ["right"], "rule", 2, 3, out, resume=True, **RUN)
    assert read_episodes(out)[0]["clairvoyant_s"] == bound

    for change, what in (
        (dict(seed=4), "seed: folder 3, now 4"),
        (dict(controller="mpc"), "controller"),
        (dict(tasks=["left"]), "tasks"),
        (dict(max_steps=100), "max_steps"),
        (dict(noise_level=2), "noise_level"),
    ):
        args = dict(tasks=["right"], controller="rule", episodes=3, seed=3, out=out, resume=True, **RUN)
        args.update(change)
        with pytest.raises(ValueError, match=what):
            evaluate(SC, **args)
    assert len(read_episodes(out)) == 2  # nothing added by a refused resume


def test_render_draws_an_episode_of_the_folder_as_it_ended(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("IDC_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "ev"
    evaluate(SC, ["right"], "rule", 1, 5, out, bound=False, **RUN)
    rec = read_episodes(out)[0]
    assert "clairvoyant_s" not in rec  # --no-bound
    args = [
        "evaluate",
        "--task",
        "right",
        "--controller",
        "rule",
        "--seed",
        "5",
        "--max-steps",
        "120",
        "--out",
        str(out),
        "--render",
        "0",
    ]
    assert main(args) == 0
    assert (out / "render" / "right_0.gif").stat().st_size > 10_000
    assert (out / "render" / "right_0.png").stat().st_size > 10_000
    # a folder whose record this drive does not reproduce is refused, and so are other settings
    rec["steps"] += 1
    (out / "episodes.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(RuntimeError, match="but .* records"):
        main(args)
    assert main([*args[:6], "6", *args[7:]]) == 2  # one line, before any episode runs
    assert "differs from the folder's (seed: folder 5, now 6)" in capsys.readouterr().err


def test_the_bounds_profile_keeps_clear_of_the_replayed_traffic_by_the_judges_own_test(tmp_path):
    """A left-turn episode's traffic replayed without the ego: the fastest profile the bound found, placed on its
    path step by step, never collides with a vehicle by :func:`~idc_control.constraints.collided` (the judge's
    test), followers exempt, and never crosses the stop line at red."""
    import numpy as np

    from idc_control.constraints import ConstraintSettings, collided
    from idc_control.situation import FOLLOWER_CONE_RAD, FOLLOWER_LATERAL_M, TaskContext
    from idc_planning.planner import pregenerated_paths
    from idc_planning.resources import resolve_config
    from idc_planning.scenario import load_scenario
    from idc_training.clairvoyant import PathBound, record_traffic, search_bounds
    from idc_training.config import EnvSettings
    from idc_training.env import SamplingEnv
    from idc_training.evaluate import episode_seed

    sc = load_scenario(resolve_config(SC))
    ctx, paths = TaskContext(sc, "left"), pregenerated_paths(sc, "left")
    env = SamplingEnv(ctx, paths, EnvSettings(warm_up_s=0.0), seed=0, cache_dir=str(tmp_path / "cache"))
    try:
        env.restart_traffic(episode_seed(0, 0, 0), 60.0, phase_spread_s=sc.cycle_s)
        env.reset()
        ego0 = env.ego.copy()
        traffic = record_traffic(env, 1200)
        searches = [PathBound(ctx, p, ego0, profile=True) for p in paths]
        search_bounds(searches, traffic)
    finally:
        env.close()
    best = min((s for s in searches if s.search.result is not None), key=lambda s: s.search.result)
    r = best.search.outcome()
    assert 20.0 < r.time_s < 60.0  # it waits for the oncoming flow, then goes
    xy, heading, _ = best.path.at_arc_length(r.s)
    s_wall = float(np.dot(ctx.entry_lane.end - best.path.xy[0], ctx.entry_lane.direction)) - 2.4 + 0.5
    for k in range(1, r.steps + 1):
        ego = np.array([xy[k, 0], xy[k, 1], r.v[k], 0.0, heading[k], 0.0])
        rows = traffic.rows(k, k)
        keep = ~best.ignored[rows.vehicle]
        dx, dy = rows.x - ego[0], rows.y - ego[1]
        lon = dx * np.cos(ego[4]) + dy * np.sin(ego[4])
        lat = -dx * np.sin(ego[4]) + dy * np.cos(ego[4])
        follower = (
            (lon < 0) & (np.abs(lat) < FOLLOWER_LATERAL_M) & (np.cos(rows.heading - ego[4]) > np.cos(FOLLOWER_CONE_RAD))
        )
        sel = keep & ~follower
        others = np.stack([rows.x[sel], rows.y[sel], np.zeros(sel.sum()), rows.heading[sel]], -1)
        # the occupancy is sampled every 0.1 m: allow that much on the 2.5 m collision distance
        assert not collided(ego, others, ConstraintSettings(collision_distance_m=2.4)), k
        if traffic.lights[k - 1] == "red":
            assert not (r.s[k - 1] <= s_wall < r.s[k]), k
