"""``python -m idc_planning``: inspect scenarios and candidate paths, benchmark path queries."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path as FsPath

from .resources import DEFAULT_SCENARIO, resolve_config
from .settings import SettingsError


def _planner_settings(args):
    from .planner import PlannerSettings

    return PlannerSettings(mode=args.mode, point_spacing_m=args.spacing)


def cmd_show(args) -> int:
    from .planner import plan
    from .plotting import render_candidates
    from .scenario import load_scenario

    scenario = load_scenario(resolve_config(args.scenario))
    tasks = scenario.task_names if args.task == "all" else (args.task,)
    for t in tasks:
        scenario.task(t)  # clear error for an unknown task
    pose = None
    if args.ego_pose is not None:
        x, y, yaw_deg = args.ego_pose
        pose = (x, y, math.radians(yaw_deg))
    settings = _planner_settings(args)
    paths = {t: plan(scenario, t, settings, pose) for t in tasks}
    for t, ps in paths.items():
        print(f"{scenario.name}/{t}: " + ", ".join(f"{p.id} ({p.length:.1f} m, {p.n} points)" for p in ps))
    if args.json:
        if len(tasks) != 1:
            raise SystemExit("--json needs a single --task, not 'all'")
        out = FsPath(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"scenario": scenario.name, "task": tasks[0], "candidates": [p.to_dict() for p in paths[tasks[0]]]}
        out.write_text(json.dumps(payload))
        print(f"wrote {out}")
    if args.png:
        print(f"wrote {render_candidates(scenario, paths, args.png)}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_benchmark

    result = run_benchmark(points=args.points, batch=args.batch, repeats=args.repeats)
    for k, v in result.items():
        print(f"{k:>28}: {v}")
    if args.json:
        FsPath(args.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m idc_planning",
        description="Static path planning of Integrated Decision and Control: candidate paths per task.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    show = sub.add_parser("show", help="plan a task's candidate paths; write them as JSON and/or PNG")
    show.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML file or name (default: %(default)s)")
    show.add_argument("--task", default="all", help="task name from the scenario, or 'all' (default)")
    show.add_argument(
        "--mode",
        choices=("pregenerated", "realtime"),
        default="pregenerated",
        help="pregenerated from the map, or realtime from --ego-pose",
    )
    show.add_argument(
        "--ego-pose",
        nargs=3,
        type=float,
        metavar=("X", "Y", "YAW_DEG"),
        help="ego pose for realtime mode: map x [m], y [m], yaw [deg]",
    )
    show.add_argument("--spacing", type=float, default=0.1, help="point spacing [m] (default: %(default)s)")
    show.add_argument("--json", help="write {scenario, task, candidates: [{id, x, y, heading, speed}]} here")
    show.add_argument("--png", help="write a picture of the intersection with the candidates here")
    show.set_defaults(func=cmd_show)
    bench = sub.add_parser("bench", help="time path queries (batch and single) and print the numbers")
    bench.add_argument("--points", type=int, default=3000, help="points on the path (default: %(default)s)")
    bench.add_argument("--batch", type=int, default=1024, help="positions per batch query (default: %(default)s)")
    bench.add_argument("--repeats", type=int, default=300, help="timed repeats (default: %(default)s)")
    bench.add_argument("--json", help="also write the numbers as JSON here")
    bench.set_defaults(func=cmd_bench)
    return parser


def run_cli(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen subcommand; a user error prints one clear line and exits 2.

    Shared by the project's command-line tools.
    """
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (SettingsError, FileNotFoundError, KeyError, ValueError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"error: {msg}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)
