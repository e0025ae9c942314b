"""``python -m idc_bridge.replay RECORDING``: a recorded drive through fusion and the tracker, off-line.

RECORDING is a recording folder (``drive.mcap`` and ``can.blf``/``can.asc``, see
:mod:`idc_bridge.recorder_node`) or an ``.mcap`` file. The replay uses the functional cores the nodes use:

1. **Fusion.** The car's CAN frames from the log go through the bridge's :class:`FrameTracker` and
   :class:`EgoFusion`; each fused state is compared with the recorded ``idc/ego_state`` of the same stamp.
   A lock-step simulation is replayed exactly (a step's frames are the car's answer to one CONTROL_CMD, read
   at the step's time, as the bridge does). On the car the fusion ran on a wall-clock timer whose times are
   not recorded: frames are read at their log times and the fusion updated at each recorded ego stamp, so
   small differences there are expected.
2. **Tracker.** Every recorded tracker cycle (a ``idc/control_cmd`` and the tracker's ``/diagnostics`` of the
   same stamp) is run again through :class:`~idc_control.tracker.Tracker`, with the inputs that cycle used
   (the diagnostics' ``age_*_s`` name their stamps; the ego is the replayed fusion's where there is one), in
   order, so that the tracker's state (path selection, held tracks, shield stop) evolves as it did. A cycle
   the node stopped for a reason only it could see (an input received too long ago) is stopped here too.
   The command sequence (:func:`~idc_control.tracker.safe_sequence`, as published) is compared with the
   recorded one.

The report lists the cycles whose commands differ by more than ``--tolerance`` (default 1e-6) and the fused
states that differ from the recorded ones; exit code 0 when nothing differs, 1 when something does, 2 when the
recording cannot be replayed.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .recorder import RecordingError, recording_files

TOLERANCE = 1e-6
MAX_LISTED = 20  # differences listed in the report (all are counted)
STAMP_MATCH_NS = 1_000_000  # an input stamp named by the diagnostics (3 decimals) matches within 1 ms


@dataclass
class Recorded:
    """The messages of a recording that a replay needs, by stamp [ns], decoded (duck-typed messages)."""

    namespace: str = ""
    metadata: dict = field(default_factory=dict)
    ego: dict = field(default_factory=dict)
    vehicles: dict = field(default_factory=dict)
    lights: dict = field(default_factory=dict)
    commands: dict = field(default_factory=dict)  # stamp -> (log time, JointTrajectory)
    diagnostics: dict = field(default_factory=dict)  # stamp -> tracker DiagnosticStatus
    candidates: list = field(default_factory=list)  # (log time, MultiDOFJointTrajectory)
    mode: str = ""
    counts: dict = field(default_factory=dict)


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_recording(mcap_path: Path) -> Recorded:
    """The stack's messages from an MCAP file written by the recorder (or by ``ros2 bag record``).

    Raises:
        RecordingError: the file cannot be read, or it holds no tracker commands.
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rec = Recorded()
    try:
        with open(mcap_path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for m in reader.iter_metadata():
                if m.name == "idc":
                    rec.metadata = dict(m.metadata)
            f.seek(0)
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            channels = summary.channels if summary is not None else {}
            cmd_topics = [c.topic for c in channels.values() if c.topic.endswith("/idc/control_cmd")]
            rec.namespace = cmd_topics[0][: -len("/idc/control_cmd")] if cmd_topics else ""
            ns = rec.namespace
            if summary is not None and summary.statistics is not None:
                rec.counts = {
                    channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items() if c in channels
                }
            needed = [
                f"{ns}/idc/{t}"
                for t in (
                    "ego_state",
                    "surrounding_vehicles",
                    "traffic_lights",
                    "control_cmd",
                    "candidate_paths",
                    "engage_state",
                )
            ] + ["/diagnostics"]
            for _, channel, message, msg in reader.iter_decoded_messages(topics=needed, log_time_order=False):
                topic = channel.topic
                if topic == f"{ns}/idc/ego_state":
                    rec.ego[_stamp(msg.header)] = msg
                elif topic == f"{ns}/idc/surrounding_vehicles":
                    rec.vehicles[_stamp(msg.header)] = msg
                elif topic == f"{ns}/idc/traffic_lights":
                    rec.lights[_stamp(msg.header)] = msg
                elif topic == f"{ns}/idc/control_cmd":
                    rec.commands[_stamp(msg.header)] = (message.log_time, msg)
                elif topic == f"{ns}/idc/candidate_paths":
                    rec.candidates.append((message.log_time, msg))
                elif topic == f"{ns}/idc/engage_state" and not rec.mode:
                    rec.mode = json.loads(msg.data).get("mode", "")
                elif topic == "/diagnostics":
                    for st in msg.status:
                        if st.name.endswith(": tracker"):
                            rec.diagnostics[_stamp(msg.header)] = st
    except (OSError, ValueError, KeyError) as exc:
        raise RecordingError(f"{mcap_path}: cannot read the recording: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - mcap raises its own kinds for a damaged file
        raise RecordingError(f"{mcap_path}: damaged or not an MCAP recording of the stack: {exc!r}") from exc
    rec.mode = rec.mode or rec.metadata.get("mode", "")
    if not rec.commands:
        raise RecordingError(f"{mcap_path}: no {ns or ''}/idc/control_cmd messages (was the tracker running?)")
    return rec


# --------------------------------------------------------------------------------------------- fusion


def _params(path: Path, node: str) -> dict:
    from idc_planning.settings import load_yaml, node_parameters

    data = node_parameters(load_yaml(path) or {}, node, source=str(path))
    return dict(data) if isinstance(data, dict) else {}


def replay_fusion(
    can_log: Path, bridge_params: Path, scenario, ctx, lockstep: bool, ego_stamps: list[int], dt_ns: int
) -> dict[int, np.ndarray]:
    """The fused ego state [p_x, p_y, v_lon, v_lat, phi, omega] by stamp [ns], from the CAN log.

    ``lockstep``: the car's frames after the k-th CONTROL_CMD are read at ``k * dt_ns`` (those before the
    first at 0); otherwise each frame at its log time and the fusion updated at each of ``ego_stamps``."""
    import can

    from idc_planning.resources import resolve_config
    from idc_planning.settings import from_mapping

    from .can_interface import CanMapping, FrameTracker, VehicleCanCodec
    from .fusion import EgoFusion, FusionSettings

    params = _params(bridge_params, "bridge")
    mapping = from_mapping(CanMapping, params.get("mapping", {}), source=f"{bridge_params}: mapping")
    settings = from_mapping(FusionSettings, params.get("fusion", {}), source=f"{bridge_params}: fusion")
    codec = VehicleCanCodec(mapping, resolve_config(mapping.dbc_file))
    frames = FrameTracker(codec, codec.vehicle_messages)
    fusion = EgoFusion(scenario.spec.geodetic_origin, mapping.steering_ratio, ctx.vehicle, settings)
    ids = {m: codec.db.get_message_by_name(m).frame_id for m in codec.command_messages}
    bridge_ids, cmd_id = set(ids.values()), ids[codec.command_messages[0]]
    out: dict[int, np.ndarray] = {}
    try:
        log = list(can.LogReader(str(can_log)))
    except Exception as exc:  # noqa: BLE001 - python-can's readers raise many kinds
        raise RecordingError(f"{can_log}: cannot read the CAN log: {exc!r}") from exc
    if lockstep:
        t_ns, pending = 0, False
        for f in log:
            if f.arbitration_id in bridge_ids:
                if f.arbitration_id == cmd_id:
                    if pending:
                        out[t_ns] = fusion.update(frames.snapshot(t_ns * 1e-9)).state
                        pending = False
                    t_ns += dt_ns
                continue
            frames.handle(f, t_ns * 1e-9)
            pending = True
        if pending:
            out[t_ns] = fusion.update(frames.snapshot(t_ns * 1e-9)).state
        return out
    stamps, i = sorted(ego_stamps), 0
    for f in log:
        while i < len(stamps) and stamps[i] * 1e-9 < f.timestamp:
            out[stamps[i]] = fusion.update(frames.snapshot(stamps[i] * 1e-9)).state
            i += 1
        if f.arbitration_id not in bridge_ids:
            frames.handle(f, f.timestamp)
    for s in stamps[i:]:
        out[s] = fusion.update(frames.snapshot(s * 1e-9)).state
    return out


# -------------------------------------------------------------------------------------------- tracker


def _at(table: dict, stamp: int | None, at_or_before: int):
    """The message of ``table`` stamped ``stamp`` (within 1 ms), else the latest stamped at or before."""
    if stamp is not None:
        near = [s for s in table if abs(s - stamp) <= STAMP_MATCH_NS]
        if near:
            s = min(near, key=lambda s: abs(s - stamp))
            return s, table[s]
    before = [s for s in table if s <= at_or_before]
    return (max(before), table[max(before)]) if before else (None, None)


def _named_stamp(kv: dict, key: str, now_ns: int) -> int | None:
    try:
        return now_ns - int(round(float(kv[key]) * 1e9))
    except (KeyError, ValueError):
        return None


class TrackerReplay:
    """A tracker (as the node loads it) and the node's input rules that a recording can show."""

    def __init__(self, scenario, task: str, params_file: Path) -> None:
        from idc_control.tracker import load_tracker_settings

        self.scenario = scenario
        self.params = _params(params_file, "tracker")
        self.settings = load_tracker_settings(params_file)
        self.timeouts = {
            k: float(self.params.get(f"{k}_timeout_s", d))
            for k, d in (("ego", 0.3), ("vehicles", 0.5), ("lights", 1.0))
        }
        self.future_tolerance = float(self.params.get("future_stamp_tolerance_s", 0.1))
        self.task = ""
        self.tracker = None
        self.switch(task)

    def switch(self, task: str) -> None:
        from idc_control.tracker import load_tracker
        from idc_planning.resources import config_dir

        if task == self.task:
            return
        folder = Path(self.params.get("models_dir", "models"))
        folder = folder if folder.is_absolute() else config_dir("idc_control") / folder
        ckpt = folder / str(self.params.get("checkpoint_pattern", "{task}.pt")).format(task=task)
        manifest = str(self.params.get("manifest_file", "") or "")
        if manifest and not Path(manifest).is_absolute():
            manifest = str(config_dir("idc_control") / manifest)
        tracker = load_tracker(ckpt, self.scenario, task, self.settings, manifest or None)
        if self.tracker is not None:
            tracker.last_command = self.tracker.last_command
        self.tracker, self.task = tracker, task

    def cycle(self, now_ns: int, ego, vehicles, lights, stamps: dict, recorded_stop: str | None):
        """One cycle as the node runs it: its input checks, then ``step`` or the controlled stop."""
        from idc_control.situation import VehicleArrays
        from idc_planning.stamps import stamp_problem

        problem = None
        for k, msg in (("ego", ego), ("vehicles", vehicles), ("lights", lights)):
            if msg is None:
                problem = f"no {k} received yet"
                break
            p = stamp_problem(k, stamps[k], now_ns, self.timeouts[k], self.future_tolerance)
            if p is not None:
                problem = f"{k} stale: {p}"
                break
        if problem is None and not self.tracker.paths:
            problem = f"no candidate paths for task {self.task}"
        if problem is None:
            problem = self.tracker.envelope_problem(ego)
        if problem is None and recorded_stop is not None:
            problem = recorded_stop
        if problem is not None:
            return self.tracker.stop(None, problem)
        return self.tracker.step(ego, vehicles if vehicles is not None else VehicleArrays.empty(), lights)


def _config_path(value: str | None, default: str) -> Path:
    from idc_planning.resources import resolve_config

    return resolve_config(value or default)


def replay(
    recording: str | Path,
    tolerance: float = TOLERANCE,
    scenario_file: str | None = None,
    tracker_params: str | None = None,
    bridge_params: str | None = None,
    ego_source: str = "fusion",
) -> dict:
    """Replay a recording (see the module doc); returns the report.

    Args:
        ego_source: ``fusion`` (the replayed fusion's ego where there is a CAN log) or ``recorded``.

    Raises:
        RecordingError: the recording cannot be read or replayed.
    """
    from idc_control.msgs import decode_command, decode_ego_state, decode_lights, decode_vehicles, encode_ego_state
    from idc_control.situation import TaskContext
    from idc_control.tracker import safe_sequence
    from idc_planning.path_msgs import decode_candidates
    from idc_planning.scenario import load_scenario

    files = recording_files(recording)
    rec = read_recording(files.mcap)
    meta = rec.metadata
    scenario = load_scenario(_config_path(scenario_file or meta.get("scenario_file"), "scenarios/crossroad.yaml"))
    tparams = tracker_params or (json.loads(meta["tracker_params"])[0] if meta.get("tracker_params") else None)
    tparams = _config_path(tparams, "tracker.yaml")
    first = rec.diagnostics[min(rec.diagnostics)] if rec.diagnostics else None
    first_kv = {kv.key: kv.value for kv in first.values} if first is not None else {}
    task = first_kv.get("task") or meta.get("task") or "left"
    report: dict = {
        "recording": str(files.folder),
        "mcap": str(files.mcap),
        "can_log": None if files.can_log is None else str(files.can_log),
        "mode": rec.mode or "unknown",
        "namespace": rec.namespace,
        "tolerance": tolerance,
        "messages": rec.counts,
    }

    fused: dict[int, np.ndarray] = {}
    fusion_report = {"replayed": False}
    if files.can_log is not None:
        dt_ns = int(round(float(meta.get("step_length_s", 0.1)) * 1e9))
        bparams = _config_path(bridge_params or meta.get("bridge_params"), "bridge.yaml")
        fused = replay_fusion(
            files.can_log,
            bparams,
            scenario,
            TaskContext(scenario, task),
            rec.mode == "simulation",
            list(rec.ego),
            dt_ns,
        )
        diffs = []
        for s, msg in sorted(rec.ego.items()):
            if s in fused:
                recorded = decode_ego_state(msg)
                d = float(np.max(np.abs(fused[s] - recorded)))
                diffs.append((s, d, recorded, fused[s]))
        bad = [x for x in diffs if not d_ok(x[1], tolerance)]
        fusion_report = {
            "replayed": True,
            "exact": rec.mode == "simulation",
            "compared": len(diffs),
            "max_state_diff": max((x[1] for x in diffs), default=None),
            "differing": len(bad),
            "differences": [
                {"stamp_s": s * 1e-9, "diff": d, "recorded": r.tolist(), "replayed": f.tolist()}
                for s, d, r, f in bad[:MAX_LISTED]
            ],
        }
    report["fusion"] = fusion_report

    tr = TrackerReplay(scenario, task, tparams)
    applied = 0
    rows, bad_cycles = [], []
    for now_ns in sorted(rec.commands):
        log_time, cmd_msg = rec.commands[now_ns]
        status = rec.diagnostics.get(now_ns)
        kv = {x.key: x.value for x in status.values} if status is not None else {}
        if kv.get("task") and kv["task"] != tr.task:
            tr.switch(kv["task"])
        while applied < len(rec.candidates) and rec.candidates[applied][0] < log_time:
            paths = decode_candidates(rec.candidates[applied][1])
            if paths and all(p.id.startswith(f"{tr.task}:") for p in paths):
                tr.tracker.set_candidates(paths)
            applied += 1
        stamps, inputs = {}, {}
        for k, table in (("ego", rec.ego), ("vehicles", rec.vehicles), ("lights", rec.lights)):
            stamps[k], inputs[k] = _at(table, _named_stamp(kv, f"age_{k}_s", now_ns), now_ns)
        ego = None
        if inputs["ego"] is not None:
            ego = decode_ego_state(inputs["ego"])
            if ego_source == "fusion" and stamps["ego"] in fused:
                ego = decode_ego_state(encode_ego_state(fused[stamps["ego"]]))  # as the bridge publishes it
        vehicles = decode_vehicles(inputs["vehicles"]) if inputs["vehicles"] is not None else None
        lights = decode_lights(inputs["lights"]) if inputs["lights"] is not None else None
        recorded_stop = None
        if kv.get("shield") == "stop":
            recorded_stop = status.message.removeprefix("controlled stop: ")
        decision = tr.cycle(now_ns, ego, vehicles, lights, stamps, recorded_stop)
        replayed = safe_sequence(decision, tr.tracker)
        recorded = decode_command(cmd_msg)
        diff = float(np.max(np.abs(replayed - recorded))) if replayed.shape == recorded.shape else float("inf")
        row = {
            "stamp_s": now_ns * 1e-9,
            "diff": diff,
            "recorded": recorded[0].tolist(),
            "replayed": replayed[0].tolist(),
            "shield_recorded": kv.get("shield"),
            "shield_replayed": decision.shield_status,
            "selected_recorded": kv.get("selected"),
            "selected_replayed": decision.chosen_id,
        }
        rows.append(row)
        if not d_ok(diff, tolerance):
            bad_cycles.append(row)
    diffs = [r["diff"] for r in rows]
    report["tracker"] = {
        "task": tr.task,
        "cycles": len(rows),
        "max_command_diff": max(diffs, default=None),
        "differing": len(bad_cycles),
        "differences": bad_cycles[:MAX_LISTED],
        "without_diagnostics": sum(1 for s in rec.commands if s not in rec.diagnostics),
    }
    report["ok"] = not bad_cycles and not (fusion_report.get("exact") and fusion_report.get("differing"))
    return report


def d_ok(diff: float, tolerance: float) -> bool:
    return bool(np.isfinite(diff) and diff <= tolerance)


def describe(report: dict) -> str:
    """The report as a few lines of text."""
    t, f = report["tracker"], report["fusion"]
    lines = [f"recording {report['recording']} ({report['mode']}): {t['cycles']} tracker cycles, task {t['task']}"]
    if f["replayed"]:
        lines.append(
            f"fusion: {f['compared']} states compared, max |diff| {f['max_state_diff']:.3g}, "
            f"{f['differing']} beyond {report['tolerance']:g}"
            + ("" if f["exact"] else " (car: approximate, see --help)")
        )
    else:
        lines.append("fusion: no CAN log, the recorded ego states are used")
    lines.append(
        f"tracker: max |command diff| {t['max_command_diff']:.3g}, {t['differing']} cycles beyond "
        f"{report['tolerance']:g}"
    )
    for r in t["differences"]:
        lines.append(
            f"  t={r['stamp_s']:.3f} s: recorded {np.round(r['recorded'], 6).tolist()} "
            f"({r['shield_recorded']}, {r['selected_recorded']}), replayed "
            f"{np.round(r['replayed'], 6).tolist()} ({r['shield_replayed']}, {r['selected_replayed']}), "
            f"diff {r['diff']:.3g}"
        )
    lines.append("same commands" if report["ok"] else "DIFFERENT")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m idc_bridge.replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", help="recording folder (drive.mcap + can.blf) or .mcap file")
    ap.add_argument(
        "--tolerance",
        type=float,
        default=TOLERANCE,
        help="largest |difference| that counts as the same (default: %(default)g)",
    )
    ap.add_argument("--scenario", help="scenario file (default: the recording's, else the shipped default)")
    ap.add_argument(
        "--tracker-params", help="tracker parameter file (default: the recording's, else config/tracker.yaml)"
    )
    ap.add_argument(
        "--bridge-params",
        help="bridge parameter file for the CAN mapping and fusion settings (default: config/bridge.yaml)",
    )
    ap.add_argument(
        "--ego",
        choices=("fusion", "recorded"),
        default="fusion",
        help="the tracker's ego: the replayed fusion's (default) or the recorded idc/ego_state",
    )
    ap.add_argument("--json", help="write the full report here")
    args = ap.parse_args(argv)
    if not args.tolerance >= 0.0:
        ap.error(f"--tolerance: expected >= 0, got {args.tolerance}")
    try:
        report = replay(
            args.recording, args.tolerance, args.scenario, args.tracker_params, args.bridge_params, args.ego
        )
    except (RecordingError, FileNotFoundError) as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    print(describe(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
