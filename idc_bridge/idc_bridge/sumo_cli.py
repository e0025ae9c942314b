"""SUMO tools: ``python -m idc_bridge.sumo_cli build|run --scenario FILE``.

``build`` generates (or finds in the cache) the SUMO files of a scenario and prints the cache folder.
``run`` simulates the scenario's traffic for ``--seconds`` and prints the vehicle count and the step time;
``--gui`` opens sumo-gui (through TraCI) to watch it; ``--throughput`` also prints, per route, the flow
that left the network after ``--warm-up`` seconds against the demand [veh/h] (a route whose throughput
stays below its demand is oversaturated: its queue grows without bound). ``--yield-gaps TASK`` prints, for a
task that gives way (``yield_to``), the share of its green during which the gap test
(:func:`idc_control.right_of_way.yield_wall`) lets an ego go that stands at the yield wall (or arrives at it at
``--gap-speed``), and the open windows: how often the traffic leaves a gap the task may take at all.
"""

from __future__ import annotations

import argparse
import sys
import time

from idc_planning.resources import DEFAULT_SCENARIO, resolve_config
from idc_planning.scenario import load_scenario


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m idc_bridge.sumo_cli", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("build", "run"):
        s = sub.add_parser(name)
        s.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario YAML (path or name)")
        s.add_argument(
            "--cache-dir", default=None, help="SUMO file cache root (default: $IDC_CACHE_DIR or <repo>/cache/sumo)"
        )
        s.add_argument("--flow-scale", type=float, default=1.0, help="factor on every traffic flow")
    b = sub.choices["build"]
    b.add_argument("--force", action="store_true", help="rebuild even if cached")
    r = sub.choices["run"]
    r.add_argument("--seconds", type=float, default=60.0, help="simulated time [s]")
    r.add_argument("--step-length", type=float, default=0.1, help="SUMO step [s]")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--gui", action="store_true", help="watch in sumo-gui (TraCI backend)")
    r.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo")
    r.add_argument("--throughput", action="store_true", help="print per-route throughput against demand")
    r.add_argument("--warm-up", type=float, default=60.0, help="throughput and gap counts start after this [s]")
    r.add_argument(
        "--yield-gaps",
        metavar="TASK",
        help="share of the task's green in which its gap test lets an ego at the yield wall go, and the open windows",
    )
    r.add_argument(
        "--gap-speed",
        type=float,
        default=0.0,
        help="--yield-gaps: the ego's speed [m/s] (0: standing "
        "just before the conflict strip; else as far before it as it needs to stop at the yellow "
        "deceleration, + 0.5 m)",
    )
    return p


class GapCounter:
    """Counts, per step of the task's green, whether :func:`~idc_control.right_of_way.yield_wall` lets an ego go
    that stands just before the first yield zone's strip (``speed`` 0) or drives towards it at ``speed`` [m/s]
    from where it could still stop at the yellow deceleration."""

    def __init__(self, scenario, task: str, speed: float = 0.0) -> None:
        import numpy as np

        from idc_control.situation import TaskContext
        from idc_control.right_of_way import yield_wall, yield_zones
        from idc_planning.path import stack_paths
        from idc_planning.planner import pregenerated_paths

        self.ctx = TaskContext(scenario, task)
        if not self.ctx.spec.yield_to:
            raise SystemExit(f"task {task!r} gives way to no route (no yield_to in the scenario)")
        paths = pregenerated_paths(scenario, task)
        self.arrays = stack_paths(paths)
        self.zone = yield_zones(self.ctx, self.arrays)[0]
        room = 0.5 + speed * speed / (2.0 * self.ctx.settings.yellow_decel_mps2)
        xy, heading, _ = paths[0].at_arc_length(np.array([self.zone.s_in - room]))
        self.ego = np.array([xy[0, 0], xy[0, 1], speed, 0.0, heading[0], 0.0])
        self._yield_wall = yield_wall
        self.green_steps = self.open_steps = 0
        self.windows: list[int] = []
        self._run = 0

    def update(self, vehicles, lights) -> None:
        if lights.get(self.zone.signal_group) != "green":
            self._close()
            return
        self.green_steps += 1
        if self._yield_wall(self.ctx, self.ego, vehicles, lights, self.arrays) is None:
            self.open_steps += 1
            self._run += 1
        else:
            self._close()

    def _close(self) -> None:
        if self._run:
            self.windows.append(self._run)
        self._run = 0

    def report(self, step_length: float) -> str:
        self._close()
        w = [n * step_length for n in self.windows]
        share = 100.0 * self.open_steps / max(self.green_steps, 1)
        return (
            f"yield gaps, task {self.ctx.task} (ego at {self.ego[2]:.1f} m/s): "
            f"green {self.green_steps * step_length:.0f} s, gap test passes {share:.1f} % of it in {len(w)} windows"
            + (f" (longest {max(w):.1f} s, mean {sum(w) / len(w):.1f} s)" if w else "")
        )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    scenario = load_scenario(resolve_config(args.scenario))
    if args.cmd == "build":
        from .sumo_net import build_network

        files = build_network(scenario, args.cache_dir, flow_scale=args.flow_scale, force=args.force)
        print(files.folder)
        return 0
    from .sumo_sim import SumoSim

    with SumoSim(
        scenario,
        step_length=args.step_length,
        seed=args.seed,
        use_gui=args.gui,
        backend=args.backend,
        cache_dir=args.cache_dir,
        flow_scale=args.flow_scale,
    ) as sim:
        n_steps = 0
        t_step = t_read = 0.0
        n_veh = 0
        present: dict[str, int] = {}
        left = [0] * len(scenario.routes)
        gaps = GapCounter(scenario, args.yield_gaps, args.gap_speed) if args.yield_gaps else None
        while sim.time < args.seconds - 1e-9:
            t0 = time.perf_counter()
            sim.step()
            t1 = time.perf_counter()
            veh = sim.vehicles()
            n_veh = len(veh)
            t_read += time.perf_counter() - t1
            if args.throughput:
                now = dict(zip(veh.ids, (int(r) for r in veh.route)))
                if sim.time > args.warm_up:
                    for vid in present.keys() - now.keys():
                        left[present[vid]] += 1
                present = now
            if gaps is not None and sim.time > args.warm_up:
                gaps.update(veh, sim.light_states())
            t_step += t1 - t0
            n_steps += 1
        kinds: dict[str, int] = {}
        for e in sim.events:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        print(
            f"scenario {scenario.name}: t = {sim.time:.1f} s, {n_veh} vehicles, "
            f"step {1e3 * t_step / max(n_steps, 1):.3f} ms + read {1e3 * t_read / max(n_steps, 1):.3f} ms "
            f"({sim.backend}), events {kinds or 'none'}"
        )
        if args.throughput:
            hours = max(args.seconds - args.warm_up, 1e-9) / 3600.0
            traffic = scenario.spec.traffic
            for code, route in scenario.routes.items():
                demand = (
                    traffic.route_overrides.get(code, traffic.veh_per_hour_per_lane)
                    * args.flow_scale
                    * len(route.entry_lanes)
                )
                print(f"route {code}: {left[route.index] / hours:7.1f} veh/h out, demand {demand:7.1f} veh/h")
        if gaps is not None:
            print(gaps.report(args.step_length))
    return 0


if __name__ == "__main__":
    sys.exit(main())
