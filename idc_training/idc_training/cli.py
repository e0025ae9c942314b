"""``python -m idc_training``: train actor and critic with GEP, and plot training curves."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.cli import run_cli
from idc_planning.settings import load_yaml

from .evaluate import EPISODE_STEPS, EPISODE_WARM_UP_S

if TYPE_CHECKING:
    from .config import TrainConfig


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The run's settings from the ``train`` options: the preset, then ``--config``, then ``--iterations``.

    ``--resume`` starts from the run's own ``DIR/config.yaml`` instead of the preset, so that a resumed run
    keeps the settings it was started with (``--config`` and ``--iterations`` still override them)."""
    from .config import make_config

    preset, overrides = args.preset or "quick", {}
    saved = Path(args.out) / "config.yaml"
    if args.resume and saved.exists():
        overrides = dict(load_yaml(saved) or {})
        if args.preset is not None and args.preset != overrides.get("preset", args.preset):
            raise SystemExit(
                f"{saved}: the run was started with preset {overrides['preset']!r}, not "
                f"{args.preset!r}; leave --preset out to resume it"
            )
        preset = overrides.get("preset", preset)
    if args.config:
        overrides.update(load_yaml(args.config) or {})
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    return make_config(preset, overrides)


def cmd_train(args) -> int:
    from idc_planning.scenario import load_scenario

    from .train import train

    cfg = train_config(args)
    scenario = load_scenario(resolve_config(args.scenario))
    scenario.task(args.task)
    summary = train(
        scenario,
        args.task,
        cfg,
        Path(args.out),
        seed=args.seed,
        device=args.device,
        resume=args.resume,
        max_wall_s=args.max_minutes * 60 if args.max_minutes else None,
        init_from=Path(args.init_from) if args.init_from else None,
    )
    print(json.dumps(summary, indent=2))
    return 0


def cmd_train_sac(args) -> int:
    from idc_planning.scenario import load_scenario

    from .sac import make_settings, train_sac

    overrides = dict(load_yaml(args.config) or {}) if args.config else {}
    if args.steps is not None:
        overrides["steps"] = args.steps
    settings = make_settings(overrides, source=args.config or "train-sac options")
    scenario = load_scenario(resolve_config(args.scenario))
    scenario.task(args.task)
    summary = train_sac(
        scenario,
        args.task,
        Path(args.out),
        settings,
        seed=args.seed,
        max_wall_s=args.minutes * 60 if args.minutes else None,
    )
    print(json.dumps(summary, indent=2))
    print(f"wrote {Path(args.out) / 'model.pt'}")
    return 0


def cmd_plot(args) -> int:
    from .plots import plot_closed_loop, plot_training

    for p in plot_training(Path(args.dir)):
        print(f"wrote {p}")
    if args.closed_loop:
        print(f"wrote {plot_closed_loop([Path(e) for e in args.closed_loop], Path(args.dir) / 'closed_loop.png')}")
    return 0


def cmd_widen(args) -> int:
    from idc_control.checkpoint import (
        check_contract,
        read_checkpoint,
        rehash_widened,
        widen_checkpoint,
        write_checkpoint,
    )
    from idc_control.situation import TaskContext
    from idc_control.tracker import encoder_settings_of
    from idc_planning.scenario import load_scenario

    scenario = load_scenario(resolve_config(args.scenario))
    data = read_checkpoint(args.checkpoint)
    meta = data["meta"]
    task = meta["observation"]["task"]
    ctx = TaskContext(scenario, task, encoder_settings_of(meta, args.checkpoint))
    data, added = widen_checkpoint(data, ctx, args.checkpoint)
    if not added:
        print(f"{args.checkpoint}: already has the observation of task {task!r}; nothing to do")
        return 0
    data = rehash_widened(data, ctx, args.checkpoint)
    check_contract(data["meta"], ctx, args.checkpoint)  # the tracker will load it
    out = Path(args.out or args.checkpoint)
    write_checkpoint(out, data)
    print(f"{out}: task {task!r}, {len(added)} new observation entries at zero weight: {', '.join(added)}")
    return 0


def cmd_bench(args) -> int:
    from idc_planning.scenario import load_scenario

    from .bench import time_env, time_iterations

    scenario = load_scenario(resolve_config(args.scenario))
    result = {}
    for compile_ in (False, True) if args.compile == "both" else (args.compile == "on",):
        for precision in args.actor_precision:
            r = time_iterations(
                scenario,
                args.task,
                args.batch,
                args.horizon,
                args.iterations,
                compile_,
                args.device,
                compile_steps=args.compile_steps,
                actor_precision=precision,
            )
            key = "compiled" if compile_ else "eager"
            result[key if precision == "float32" else f"{key}_{precision}"] = r
            print(json.dumps(r))
    if args.env_steps:
        result["env"] = time_env(scenario, args.task, args.env_steps)
        print(json.dumps(result["env"]))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


def cmd_demo(args) -> int:
    from idc_control.checkpoint import shipped_model
    from idc_control.tracker import load_tracker
    from idc_planning.planner import pregenerated_paths
    from idc_planning.plotting import render_candidates
    from idc_planning.scenario import load_scenario

    from .config import EnvSettings
    from .env import SamplingEnv
    from .episode import run_episode
    from idc_bridge.report import animate_episode, plot_episode

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(resolve_config(args.scenario))
    paths = {t: pregenerated_paths(scenario, t) for t in scenario.task_names}
    print(f"wrote {render_candidates(scenario, paths, out / 'candidates.png')}")
    ckpt = Path(args.checkpoint) if args.checkpoint else shipped_model(args.task)
    tracker = load_tracker(ckpt, scenario, args.task)
    env = SamplingEnv(tracker.ctx, paths[args.task], EnvSettings(warm_up_s=args.warm_up), seed=args.seed)
    try:
        log = run_episode(env, tracker, record_vehicles=True)
    finally:
        env.close()
    summary = log.summary()
    summary.update({"scenario": scenario.name, "checkpoint": str(ckpt), "seed": args.seed})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log.save(out / "episode.json")
    print(f"wrote {plot_episode(log, out / 'episode.png')}")
    if not args.no_animation:
        print(f"wrote {animate_episode(log, scenario, paths[args.task], out / 'episode.gif')}")
    print(json.dumps(summary, indent=2))
    print(f"wrote {out / 'summary.json'}")
    return 0


def cmd_evaluate(args) -> int:
    from idc_planning.scenario import load_scenario

    from .evaluate import evaluate

    scenario = load_scenario(resolve_config(args.scenario))
    tasks = scenario.task_names if args.task == "all" else (args.task,)
    for t in tasks:
        scenario.task(t)
    if args.controller == "sac":  # refuse a missing or mismatched checkpoint here, not in every worker
        from .evaluate import make_controller

        for t in tasks:
            make_controller("sac", scenario, t, args.checkpoint)
    if args.tracker_params:  # refuse a bad file here, not in every worker
        from idc_control.tracker import load_tracker_settings

        load_tracker_settings(args.tracker_params)
    flow = scenario.spec.traffic.veh_per_hour_per_lane
    flow_scale = (args.flow / flow) if args.flow is not None and flow > 0 else 1.0
    if args.render is not None:
        from .evaluate import render

        for t in tasks:
            rec = render(
                args.scenario,
                t,
                args.controller,
                args.render,
                args.seed,
                Path(args.out),
                checkpoint=args.checkpoint,
                flow_scale=flow_scale,
                noise_level=args.noise_level,
                max_steps=args.max_steps,
                tracker_params=args.tracker_params,
                warm_up_s=args.warm_up,
            )
            print(
                f"{t} episode {args.render}: {rec['outcome']} after {rec['steps'] * 0.1:.1f} s; wrote "
                f"{Path(args.out) / 'render' / f'{t}_{args.render}.gif'} and .png"
            )
        return 0
    evaluate(
        args.scenario,
        tasks,
        args.controller,
        args.episodes,
        args.seed,
        Path(args.out),
        workers=args.workers,
        checkpoint=args.checkpoint,
        flow_scale=flow_scale,
        noise_level=args.noise_level,
        max_steps=args.max_steps,
        tracker_params=args.tracker_params,
        warm_up_s=args.warm_up,
        resume=args.resume,
        bound=not args.no_bound,
    )
    print((Path(args.out) / "table.md").read_text())
    print(f"wrote {Path(args.out) / 'summary.json'}")
    return 0


def cmd_imitate(args) -> int:
    from idc_planning.settings import from_mapping

    from .imitate import ImitationSettings, imitate

    settings = from_mapping(
        ImitationSettings,
        {"states": args.states, "mpc_share": args.mpc_share, "epochs": args.epochs},
        source="imitate options",
    )
    summary = imitate(
        args.scenario,
        args.task,
        Path(args.out),
        settings,
        seed=args.seed,
        workers=args.workers,
        policy=args.policy,
        data_files=tuple(args.data or ()),
    )
    print(json.dumps(summary, indent=2))
    print(f"wrote {Path(args.out) / 'model.pt'}")
    return 0


def cmd_exp3_deprecated(args) -> int:
    """The old top-level ``exp3``: one line to the new spelling, then ``experiment exp3``."""
    from .experiments import cmd_experiment

    print(
        "`python -m idc_training exp3` is deprecated: use `python -m idc_training experiment exp3` (same options)",
        file=sys.stderr,
    )
    return cmd_experiment(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m idc_training", description="Offline training of the IDC actor and critic (GEP)."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    tr = sub.add_parser("train", help="train a task's actor and critic")
    tr.add_argument("--task", required=True, help="task name of the scenario (left, straight, right)")
    tr.add_argument(
        "--preset",
        choices=("quick", "paper"),
        default=None,
        help="quick: ~1 h on 2 CPU cores; paper: Table III (default: quick; with --resume: the run's own)",
    )
    tr.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    tr.add_argument("--out", required=True, help="run folder (checkpoints, logs, TensorBoard)")
    tr.add_argument("--iterations", type=int, help="override the preset's iteration count")
    tr.add_argument("--config", help="YAML file of TrainConfig overrides (validated)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 (default: %(default)s)")
    tr.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out exactly where it stopped, with its own DIR/config.yaml",
    )
    tr.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this much wall time")
    tr.add_argument(
        "--init-from",
        help="continue training a checkpoint (e.g. config/models/left.pt) with a "
        "fresh buffer: weights, rho and iteration count carry over",
    )
    tr.set_defaults(func=cmd_train)
    be = sub.add_parser("bench", help="time GEP iterations and sampling-environment steps")
    be.add_argument("--task", default="left")
    be.add_argument("--scenario", default=DEFAULT_SCENARIO)
    be.add_argument("--batch", type=int, default=1024)
    be.add_argument("--horizon", type=int, default=25)
    be.add_argument("--iterations", type=int, default=10, help="timed iterations (default: %(default)s)")
    be.add_argument("--compile", choices=("on", "off", "both"), default="both")
    be.add_argument(
        "--compile-steps",
        type=int,
        default=None,
        help="rollout steps per compiled graph (default: the quick preset's); the first compile of a "
        "new length takes minutes, inductor's cache makes later ones ~30 s",
    )
    be.add_argument(
        "--actor-precision",
        nargs="+",
        choices=("auto", "float32", "bfloat16"),
        default=["auto"],
        help="the training config's actor_precision, one timing each (default: %(default)s, the quick "
        "preset's: bfloat16 where the hardware has it)",
    )
    be.add_argument("--env-steps", type=int, default=2000, help="timed environment steps (0: skip)")
    be.add_argument("--device", default="cpu")
    be.add_argument("--json", help="also write the numbers as JSON here")
    be.set_defaults(func=cmd_bench)
    de = sub.add_parser("demo", help="one closed-loop episode of the tracker in SUMO: summary, plots, GIF")
    de.add_argument("--task", default="left")
    de.add_argument("--scenario", default=DEFAULT_SCENARIO)
    de.add_argument("--checkpoint", help="default: config/models/<task>.pt")
    de.add_argument("--seed", type=int, default=7, help="SUMO and start-state seed (default: %(default)s)")
    de.add_argument("--warm-up", type=float, default=60.0, help="traffic warm-up [s] (default: %(default)s)")
    de.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    de.add_argument("--no-animation", action="store_true", help="skip the GIF")
    de.set_defaults(func=cmd_demo)
    ev = sub.add_parser("evaluate", help="closed-loop episodes in SUMO; Table IV metrics to summary.json")
    ev.add_argument("--task", default="all", help="a task of the scenario, or all (default)")
    ev.add_argument(
        "--controller",
        choices=("idc", "idc-noshield", "mpc", "rule", "sac"),
        default="idc",
        help="idc (critic + actor + QP shield), idc-noshield (the networks alone), mpc (Ipopt), "
        "rule (speed-profile search + PID tracking), sac (model-free RL baseline, no shield)",
    )
    ev.add_argument("--episodes", type=int, default=100, help="episodes per task (default: %(default)s)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--flow", type=float, help="veh/h per lane (default: the scenario's)")
    ev.add_argument("--noise-level", type=int, default=0, help="Table V observation noise level 0..6")
    ev.add_argument("--scenario", default=DEFAULT_SCENARIO)
    ev.add_argument(
        "--checkpoint",
        help="IDC checkpoint (default: config/models/<task>.pt); for sac a "
        "train-sac model.pt (default: config/models/sac_<task>.pt)",
    )
    ev.add_argument("--workers", type=int, default=1, help="worker processes, one SUMO each")
    ev.add_argument(
        "--max-steps",
        type=int,
        default=EPISODE_STEPS,
        help="episode length limit [steps of 0.1 s] (default: %(default)s, two signal cycles)",
    )
    ev.add_argument(
        "--tracker-params",
        help="tracker parameter file (e.g. config/tracker.yaml) whose shield, "
        "hysteresis and envelope settings IDC uses (default: built-in)",
    )
    ev.add_argument(
        "--warm-up",
        type=float,
        default=EPISODE_WARM_UP_S,
        help="fresh traffic before each episode runs this long [s] plus a uniform part of one signal "
        "cycle (default: %(default)s); the left lane is below capacity (150 veh/h), so a longer "
        "one does not lengthen its queue",
    )
    ev.add_argument("--out", required=True, help="output folder")
    ev.add_argument(
        "--resume",
        action="store_true",
        help="add the episodes OUT lacks up to --episodes per task (the folder's settings must be these; "
        "a run cut off keeps every finished episode) and the bound of records without one",
    )
    ev.add_argument(
        "--no-bound",
        action="store_true",
        help="skip each episode's clairvoyant bound (a replay of its traffic without the ego, ~1-3 s)",
    )
    ev.add_argument(
        "--render",
        type=int,
        metavar="K",
        help="drive episode K again with these settings and draw it to OUT/render/<task>_K.gif and .png "
        "(as the demo does); where OUT holds an evaluation, it must end as recorded",
    )
    ev.set_defaults(func=cmd_evaluate)
    sa = sub.add_parser(
        "train-sac",
        help="train the model-free RL baseline (SAC, sparse reward) of Table IV",
        description="Soft actor-critic on the IDC observation of the path the ego starts on, in SUMO "
        "(SamplingEnv), with the paper's sparse reward: +100 passing the junction, -100 collision, "
        "leaving the road or entering on red, 0 otherwise. Writes OUT/model.pt (load it with "
        "`evaluate --controller sac --checkpoint OUT/model.pt`), summary.json, metrics.jsonl, "
        "episodes.jsonl and TensorBoard scalars in OUT/tb. Ends at --steps, --minutes or SIGTERM, "
        "always with a checkpoint.",
    )
    sa.add_argument("--task", required=True, choices=("left", "straight", "right"), help="task of the scenario")
    sa.add_argument("--out", required=True, help="run folder")
    sa.add_argument("--steps", type=int, help="environment steps (default: SACSettings.steps, 1e6)")
    sa.add_argument("--minutes", type=float, help="stop (with a checkpoint) after this much wall time")
    sa.add_argument("--seed", type=int, default=0, help="SUMO, start-state and network seed (default: %(default)s)")
    sa.add_argument("--config", help="YAML file of SACSettings overrides (validated; e.g. step_cost: 0.1)")
    sa.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    sa.set_defaults(func=cmd_train_sac)
    wi = sub.add_parser(
        "widen",
        help="fit a trained checkpoint (IDC or SAC) to its task after the scenario gave "
        "the task more watched routes: new inputs at zero weight, same decisions",
    )
    wi.add_argument("checkpoint", help="checkpoint file (its task is read from it)")
    wi.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    wi.add_argument("--out", help="where to write the widened checkpoint (default: replace the input)")
    wi.set_defaults(func=cmd_widen)
    pl = sub.add_parser("plot", help="draw training curves and evaluation rates of a run folder to PNG")
    pl.add_argument("dir", help="run folder")
    pl.add_argument(
        "--closed-loop",
        nargs="+",
        metavar="EVAL_DIR",
        help="also DIR/closed_loop.png: the outcome rates of these evaluate folders (of the run's "
        "snapshots, say) against the training wall time of the model each drove",
    )
    pl.set_defaults(func=cmd_plot)
    im = sub.add_parser(
        "imitate",
        help="fit actor and critic to the MPC's decisions in SUMO (a start for GEP: train --init-from OUT/model.pt)",
    )
    im.add_argument("--task", required=True, help="task name of the scenario (left, straight, right)")
    im.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    im.add_argument("--states", type=int, default=4000, help="MPC-labelled states to collect (default: %(default)s)")
    im.add_argument("--policy", help="checkpoint that drives (1 - --mpc-share) of the steps (DAgger)")
    im.add_argument("--mpc-share", type=float, default=1.0, help="share of steps the MPC drives (default: 1)")
    im.add_argument("--data", action="append", help="data.npz of an earlier round to fit on as well (repeatable)")
    im.add_argument("--epochs", type=int, default=200, help="passes over the data (default: %(default)s)")
    im.add_argument("--workers", type=int, default=1, help="worker processes, one SUMO and MPC each")
    im.add_argument("--seed", type=int, default=0)
    im.add_argument("--out", required=True, help="output folder (model.pt, data.npz, summary.json)")
    im.set_defaults(func=cmd_imitate)
    from .experiments import add_exp3_arguments, add_experiment_parser

    x3 = sub.add_parser("exp3", help="deprecated: `experiment exp3` (same options)")
    add_exp3_arguments(x3)
    x3.set_defaults(func=cmd_exp3_deprecated, experiment="exp3")
    from .optimality import add_optimality_parser
    from .safety import add_safety_parser

    add_optimality_parser(add_experiment_parser(sub))
    add_safety_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_cli(build_parser(), argv)
