"""Recording a drive: the ``/idc/*`` topics to MCAP, the raw CAN frames to a python-can log (no rclpy here).

* :class:`McapRecording` writes serialized ROS 2 messages (CDR, as received) into an MCAP file with the
  ``ros2`` profile: one ``ros2msg`` schema per message type (the full definition, dependencies appended as
  rosbag2 writes them), one channel per topic. ``ros2 bag info/play`` (rosbag2's MCAP storage), Foxglove and
  ``mcap`` + ``mcap-ros2-support`` read it.
* :class:`CanLog` listens on a python-can bus and writes every frame with python-can's own writers
  (``.blf`` binary logging format, or ``.asc`` text), which ``can.LogReader`` reads back.
* :data:`KNOWN_TOPICS` is what the stack publishes, with the QoS to subscribe with; :func:`qos_for` picks
  the QoS for any other topic from its publishers (as ``ros2 bag record`` adapts to them).

The node is :mod:`idc_bridge.recorder_node`; :mod:`idc_bridge.replay` reads both files back.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

from . import ros2msg

#: MCAP file and CAN log inside a recording folder
MCAP_NAME = "drive.mcap"
CAN_LOG_NAMES = ("can.blf", "can.asc")
CAN_LOG_FORMATS = ("blf", "asc")

#: topic (relative: under the node's namespace) -> (type, durability) of what the stack publishes
KNOWN_TOPICS: dict[str, tuple[str, str]] = {
    "idc/ego_state": ("nav_msgs/msg/Odometry", "volatile"),
    "idc/surrounding_vehicles": ("sensor_msgs/msg/PointCloud2", "volatile"),
    "idc/traffic_lights": ("sensor_msgs/msg/JointState", "volatile"),
    "idc/control_cmd": ("trajectory_msgs/msg/JointTrajectory", "volatile"),
    "idc/selected_path": ("nav_msgs/msg/Path", "volatile"),
    "idc/candidate_paths": ("trajectory_msgs/msg/MultiDOFJointTrajectory", "transient_local"),
    "idc/task": ("std_msgs/msg/String", "transient_local"),
    "idc/engage": ("std_msgs/msg/Bool", "transient_local"),
    "idc/engage_state": ("std_msgs/msg/String", "transient_local"),
    "idc/episode": ("std_msgs/msg/String", "transient_local"),
    "idc/tracker/markers": ("visualization_msgs/msg/MarkerArray", "volatile"),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", "volatile"),
    "/clock": ("rosgraph_msgs/msg/Clock", "volatile"),
}
#: topics recorded when discovered: under these prefixes (relative: under the namespace), or these names
RECORDED_PREFIXES = ("idc/",)
RECORDED_ABSOLUTE = ("/diagnostics", "/clock", "/tf", "/tf_static")


class RecordingError(RuntimeError):
    """A recording cannot be written or read; the text says which file and why."""


def message_definition(type_name: str) -> str:
    """The ``ros2msg`` definition of a type as rosbag2 stores it in MCAP
    (:func:`idc_bridge.ros2msg.message_definition`).

    Raises:
        RecordingError: the type or one it uses has no installed definition.
    """
    try:
        return ros2msg.message_definition(type_name)
    except ros2msg.MessageDefinitionError as exc:
        raise RecordingError(str(exc)) from None


def qos_for(publishers: list[tuple[str, str]]) -> tuple[str, str]:
    """(reliability, durability) to subscribe with, given each publisher's (reliability, durability): reliable
    only if every publisher is, transient_local only if every publisher is (a stricter request than one
    publisher offers would not match it); no publisher yet: reliable, volatile."""
    if not publishers:
        return "reliable", "volatile"
    rel = "reliable" if all(r == "reliable" for r, _ in publishers) else "best_effort"
    dur = "transient_local" if all(d == "transient_local" for _, d in publishers) else "volatile"
    return rel, dur


def compatible(subscription: tuple[str, str], publisher: tuple[str, str]) -> bool:
    """Whether a subscription's (reliability, durability) matches a publisher's (DDS: the reader may not ask
    for more than the writer offers)."""
    return not (
        (subscription[0] == "reliable" and publisher[0] != "reliable")
        or (subscription[1] == "transient_local" and publisher[1] != "transient_local")
    )


def is_recorded(topic: str, namespace: str) -> bool:
    """Whether a fully qualified ``topic`` is one the recorder takes, for a recorder in ``namespace``."""
    ns = namespace.rstrip("/")
    return topic in RECORDED_ABSOLUTE or any(topic.startswith(f"{ns}/{p}") for p in RECORDED_PREFIXES)


def resolve(topic: str, namespace: str) -> str:
    """A relative topic of :data:`KNOWN_TOPICS` under ``namespace``; an absolute one as it is."""
    return topic if topic.startswith("/") else f"{namespace.rstrip('/')}/{topic}"


class McapRecording:
    """An MCAP file being written; thread-safe. ``add`` takes serialized messages as received from DDS."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot write the recording {self.path}: {exc}") from exc
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="idc_bridge.recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._open = True
        if metadata:
            self._writer.add_metadata("idc", {k: str(v) for k, v in metadata.items()})

    def channel(self, topic: str, type_name: str) -> int:
        """The channel id of ``topic`` (registered, with its type's schema, on first use)."""
        with self._lock:
            if topic in self._channels:
                return self._channels[topic]
            try:
                pkg, name = ros2msg.split_name(type_name)
            except ros2msg.MessageDefinitionError as exc:
                raise RecordingError(str(exc)) from None
            full = f"{pkg}/msg/{name}"
            if full not in self._schemas:
                self._schemas[full] = self._writer.register_schema(
                    name=full, encoding="ros2msg", data=message_definition(full).encode()
                )
            cid = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[full])
            self._channels[topic], self._sequence[topic], self.counts[topic] = cid, 0, 0
            return cid

    def add(self, topic: str, type_name: str, data: bytes, log_time_ns: int | None = None) -> None:
        """One serialized message of ``topic``, logged at ``log_time_ns`` (default: now, wall clock)."""
        cid = self.channel(topic, type_name)
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            if not self._open:
                return
            self._sequence[topic] += 1
            self.counts[topic] += 1
            self._writer.add_message(
                channel_id=cid, log_time=t, data=bytes(data), publish_time=t, sequence=self._sequence[topic]
            )

    def close(self) -> None:
        """Write the summary and close the file (once; later ``add`` calls are dropped)."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            self._writer.finish()
            self._file.close()


class CanLog:
    """Every frame of a python-can bus into a log file (``.blf`` or ``.asc`` by suffix), on a notifier thread.

    The bus is opened here from its python-can ``interface``, ``channel`` and further ``options`` (nothing is
    sent on it, so the log has exactly the bus's traffic), and closed by :meth:`close`."""

    def __init__(self, path: str | Path, interface: str, channel: str, bitrate: int = 500000, **options) -> None:
        import can

        self.path = Path(path)
        if self.path.suffix.lstrip(".") not in CAN_LOG_FORMATS:
            raise RecordingError(f"CAN log {self.path}: the suffix must be one of {['.' + f for f in CAN_LOG_FORMATS]}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.bus = can.Bus(
                interface=interface, channel=channel, bitrate=bitrate, receive_own_messages=False, **options
            )
        except Exception as exc:  # noqa: BLE001 - python-can raises many kinds; one line names the bus
            raise RecordingError(f"CAN log: cannot open {interface!r} channel {channel!r}: {exc}") from exc
        self.writer = can.Logger(str(self.path))
        self.frames = 0
        self.notifier = can.Notifier(self.bus, [_one_channel(self)], timeout=0.05)

    def close(self) -> None:
        """Stop listening, flush the log (the notifier stops its listeners) and close the bus; once."""
        if self.notifier is None:
            return
        self.notifier.stop(timeout=1.0)
        self.notifier = None
        self.bus.shutdown()


def _one_channel(log: CanLog):
    """The python-can listener that writes each frame into ``log`` as channel 1 (the log holds one bus; the
    writers would read a number out of a channel name like ``vcan_3f2a1`` and refuse one too large) and counts
    it."""
    import copy

    import can

    class Writer(can.Listener):
        def on_message_received(self, msg) -> None:
            frame = copy.copy(msg)
            frame.channel = None
            log.writer.on_message_received(frame)
            log.frames += 1

        def stop(self) -> None:
            log.writer.stop()

    return Writer()


@dataclass(frozen=True)
class RecordingFiles:
    """The files of one recording folder."""

    folder: Path
    mcap: Path
    can_log: Path | None


def recording_files(path: str | Path) -> RecordingFiles:
    """The MCAP file and CAN log of a recording: a folder holding :data:`MCAP_NAME` (and a CAN log), or an
    ``.mcap`` file (its CAN log beside it, if any).

    Raises:
        RecordingError: no MCAP file there.
    """
    p = Path(path)
    mcap = p / MCAP_NAME if p.is_dir() else p
    if not mcap.is_file() or mcap.suffix != ".mcap":
        raise RecordingError(f"{path}: no recording (expected a folder with {MCAP_NAME}, or an .mcap file)")
    logs = [mcap.parent / n for n in CAN_LOG_NAMES if (mcap.parent / n).is_file()]
    return RecordingFiles(mcap.parent, mcap, logs[0] if logs else None)


def summary_json(rec: McapRecording, can_log: CanLog | None) -> dict:
    """What a recording holds: messages per topic, CAN frames, file paths."""
    return {
        "mcap": str(rec.path),
        "messages": dict(sorted(rec.counts.items())),
        "can_log": None if can_log is None else str(can_log.path),
        "can_frames": None if can_log is None else can_log.frames,
    }


def recording_summary(folder: str | Path) -> dict:
    """What a finished recording folder holds (from the MCAP summary and the CAN log), as
    :func:`summary_json` gives it for an open one.

    Raises:
        RecordingError: no recording there.
    """
    import can
    from mcap.reader import make_reader

    files = recording_files(folder)
    with open(files.mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {}
    if summary is not None and summary.statistics is not None:
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    frames = None if files.can_log is None else sum(1 for _ in can.LogReader(str(files.can_log)))
    return {
        "mcap": str(files.mcap),
        "messages": dict(sorted(counts.items())),
        "can_log": None if files.can_log is None else str(files.can_log),
        "can_frames": frames,
    }
