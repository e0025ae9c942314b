"""ROS 2 node ``recorder``: records a drive, on the car or in simulation, beside the stack's nodes.

    python -m idc_bridge.recorder_node --ros-args -p output_dir:=recordings -p can.interface:=socketcan \\
        -p can.channel:=can0

Into ``<output_dir>/<name>/`` (``name`` empty: the start time, ``YYYYmmdd-HHMMSS``): ``drive.mcap`` with
every ``idc/*`` topic under the node's namespace, ``/diagnostics``, ``/clock`` and ``/tf`` (serialized as
received; see :mod:`idc_bridge.recorder`), and with ``can.interface`` set, ``can.blf`` (or ``.asc``,
``can_log_format``) with every frame on that bus. The stack's own topics are subscribed at start with the QoS
their publishers use; any other matching topic when it is discovered (every ``discovery_period_s``), with the
QoS its publishers offer. The files are closed when the node shuts down (SIGINT).
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from idc_planning.spin_node import run_node

from .recorder import (
    CAN_LOG_FORMATS,
    KNOWN_TOPICS,
    MCAP_NAME,
    CanLog,
    McapRecording,
    RecordingError,
    compatible,
    is_recorded,
    qos_for,
    resolve,
    summary_json,
)

_REL = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DUR = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
DEPTH = 100  # subscription history: a burst the executor has not taken yet is kept, not dropped [messages]


def message_class(type_name: str):
    """``pkg/msg/Name`` -> the generated Python class."""
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _policy_name(policy, table: dict) -> str:
    return next((k for k, v in table.items() if v == policy), "unknown")


class RecorderNode(Node):
    def __init__(self, metadata: dict[str, str] | None = None, can_options: dict | None = None, **kwargs) -> None:
        """``metadata``: written into the MCAP file (``idc``); ``can_options``: more python-can bus arguments
        (e.g. a CanHub's host and port)."""
        super().__init__("recorder", **kwargs)

        def d(name: str, value, doc: str) -> None:  # every parameter is read at start-up only
            self.declare_parameter(name, value, ParameterDescriptor(description=doc, read_only=True))

        d("output_dir", "recordings", "folder the recordings go into")
        d("name", "", "this recording's folder name; empty: the start time (YYYYmmdd-HHMMSS)")
        d("discovery_period_s", 0.5, "how often new topics are looked for [s]")
        d("can.interface", "", "python-can interface of the bus to log ('' = no CAN log), e.g. socketcan")
        d("can.channel", "", "its channel, e.g. can0")
        d("can.bitrate", 500000, "bit rate [bit/s]")
        d("can_log_format", "blf", f"CAN log format, one of {list(CAN_LOG_FORMATS)}")
        d(
            "metadata_json",
            "",
            "a JSON object of strings written into the MCAP file as metadata 'idc' (what the "
            "replay needs to know: scenario_file, task, mode, step_length_s, parameter files)",
        )
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        if p("metadata_json"):
            try:
                extra = json.loads(p("metadata_json"))
            except json.JSONDecodeError as exc:
                raise ValueError(f"parameter metadata_json: not JSON: {exc}") from None
            if not isinstance(extra, dict):
                raise ValueError(f"parameter metadata_json: expected a JSON object, got {type(extra).__name__}")
            extra = {k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()}
            metadata = {**extra, **(metadata or {})}
        if p("can_log_format") not in CAN_LOG_FORMATS:
            raise ValueError(
                f"parameter can_log_format: expected one of {list(CAN_LOG_FORMATS)}, got {p('can_log_format')!r}"
            )
        if not p("discovery_period_s") > 0.0:
            raise ValueError(f"parameter discovery_period_s: expected > 0, got {p('discovery_period_s')}")
        self.folder = Path(p("output_dir")) / (p("name") or time.strftime("%Y%m%d-%H%M%S"))
        self.recording = McapRecording(self.folder / MCAP_NAME, metadata)
        self.can_log: CanLog | None = None
        if p("can.interface"):
            try:
                self.can_log = CanLog(
                    self.folder / f"can.{p('can_log_format')}",
                    p("can.interface"),
                    p("can.channel"),
                    p("can.bitrate"),
                    **(can_options or {}),
                )
            except RecordingError:
                self.recording.close()
                raise
        self.subscriptions_by_topic: dict[str, object] = {}
        self.qos_by_topic: dict[str, tuple[str, str]] = {}
        ns = self.get_namespace()
        for topic, (type_name, durability) in KNOWN_TOPICS.items():
            self._subscribe(resolve(topic, ns), type_name, "reliable", durability)
        self.create_timer(p("discovery_period_s"), self._discover)
        self.get_logger().info(
            f"recording into {self.folder}"
            + (f" (CAN {p('can.interface')} {p('can.channel')})" if self.can_log else "")
        )

    def _subscribe(self, topic: str, type_name: str, reliability: str, durability: str) -> None:
        qos = QoSProfile(depth=DEPTH, reliability=_REL[reliability], durability=_DUR[durability])
        rec = self.recording

        def on_message(data: bytes, topic=topic, type_name=type_name) -> None:
            rec.add(topic, type_name, data)

        old = self.subscriptions_by_topic.get(topic)
        if old is not None:
            self.destroy_subscription(old)
        self.subscriptions_by_topic[topic] = self.create_subscription(
            message_class(type_name), topic, on_message, qos, raw=True
        )
        self.qos_by_topic[topic] = (reliability, durability)

    def _discover(self) -> None:
        """Subscribe to new matching topics, and again to a topic whose publisher our QoS does not match (a
        best-effort sensor publisher, a volatile one where the stack latches)."""
        ns = self.get_namespace()
        for topic, types in self.get_topic_names_and_types():
            if not is_recorded(topic, ns) or len(types) != 1:
                continue
            if topic in self.subscriptions_by_topic and self.subscriptions_by_topic[topic] is None:
                continue  # could not be recorded
            pubs = [
                (_policy_name(i.qos_profile.reliability, _REL), _policy_name(i.qos_profile.durability, _DUR))
                for i in self.get_publishers_info_by_topic(topic)
            ]
            current = self.qos_by_topic.get(topic)
            if current is not None and all(compatible(current, p) for p in pubs):
                continue
            try:
                self._subscribe(topic, types[0], *qos_for(pubs))
            except (RecordingError, ImportError, AttributeError, ValueError) as exc:
                self.subscriptions_by_topic[topic] = None  # not again
                self.get_logger().warning(f"topic {topic} ({types[0]}) not recorded: {exc}")
            if current is not None:
                self.get_logger().info(f"{topic}: subscribed again with {qos_for(pubs)} to match its publishers")

    def summary(self) -> dict:
        return summary_json(self.recording, self.can_log)

    def close(self) -> None:
        """Stop the CAN log and finish the MCAP file (also on shutdown)."""
        if self.can_log is not None:
            self.can_log.close()
        self.recording.close()

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, "recorder", args, refused=(RecordingError,))


if __name__ == "__main__":
    import sys

    sys.exit(main())
