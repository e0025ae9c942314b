"""A live view in the Foxglove app without a ROS bridge: the ``foxglove-sdk`` WebSocket server. No rclpy.

Every relayed topic becomes a channel of ROS 2 CDR messages with its ``ros2msg`` schema (the encoding
``ros2 bag`` writes into MCAP files and ``foxglove_bridge`` serves), under the topic's ROS name, so that one
Foxglove layout shows a live drive, a recording and a ``foxglove_bridge`` connection alike. The ego's
transform goes out on ``/tf`` as ``foxglove.FrameTransforms`` (the tf2 message package is not part of every
install). Messages of latched topics (published once, as the candidate paths) are kept and sent again every
``latched_repeat_s`` to whoever is subscribed, so that an app connecting later still shows them.
"""

from __future__ import annotations

import time
from typing import Mapping

from .ros2msg import message_definition
from .viz import TF_TOPIC, FoxgloveSettings

SDK_PIN = "foxglove-sdk==0.30.3"


class FoxgloveUnavailable(RuntimeError):
    """The Foxglove server cannot start (SDK not installed, port taken); the text says which and what to do."""


class FoxgloveLive:
    """A running Foxglove WebSocket server relaying serialized ROS messages.

    Args:
        settings: host, port, latched repeat period.
        topics: ROS topic name (absolute, as the app shows it) -> message type ``package/msg/Type``.
        latched: the topics among ``topics`` whose last message is sent again for late clients.
        name: the server's name in the app.
    """

    def __init__(
        self, settings: FoxgloveSettings, topics: Mapping[str, str], latched: tuple[str, ...] = (), name: str = "idc"
    ) -> None:
        try:
            import foxglove
            from foxglove import messages
            from foxglove.channels import FrameTransformsChannel
        except ImportError as exc:
            raise FoxgloveUnavailable(
                f"foxglove.enabled is true but the Foxglove SDK is not installed ({exc}); pip install {SDK_PIN}"
            ) from None
        self._messages = messages
        self.settings = settings
        self.context = foxglove.Context()  # channels of this server only: a second server in the process is apart
        try:
            self.server = foxglove.start_server(name=name, host=settings.host, port=settings.port, context=self.context)
        except RuntimeError as exc:
            raise FoxgloveUnavailable(f"Foxglove server on {settings.host}:{settings.port}: {exc}") from None
        self.channels = {}
        for topic, type_name in topics.items():
            schema = foxglove.Schema(
                name=type_name, encoding="ros2msg", data=message_definition(type_name).encode("utf-8")
            )
            self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self.context)
        self.tf = FrameTransformsChannel(TF_TOPIC, context=self.context)
        self.latched = tuple(t for t in latched if t in self.channels)
        self._last: dict[str, bytes] = {}
        self._repeated_at = time.monotonic()
        self.sent = {topic: 0 for topic in self.channels}

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self.server.port

    def wanted(self, topic: str) -> bool:
        """Whether a client is subscribed to ``topic``'s channel."""
        return self.channels[topic].has_sinks()

    def log(self, topic: str, cdr: bytes) -> None:
        """Send a serialized ROS message (CDR with its 4-byte encapsulation header) on ``topic``'s channel."""
        ch = self.channels[topic]
        if topic in self.latched:
            self._last[topic] = bytes(cdr)
        if ch.has_sinks():
            ch.log(bytes(cdr))
            self.sent[topic] += 1

    def log_transform(self, parent: str, child: str, x: float, y: float, qz: float, qw: float, stamp_ns: int) -> None:
        """Send the transform ``parent`` -> ``child`` (translation x, y [m], yaw quaternion z, w) stamped
        ``stamp_ns`` [ns] on ``/tf``."""
        if not self.tf.has_sinks():
            return
        m = self._messages
        t = m.FrameTransform(
            timestamp=m.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000),
            parent_frame_id=parent,
            child_frame_id=child,
            translation=m.Vector3(x=float(x), y=float(y), z=0.0),
            rotation=m.Quaternion(x=0.0, y=0.0, z=float(qz), w=float(qw)),
        )
        self.tf.log(m.FrameTransforms(transforms=[t]))

    def repeat_latched(self, now_s: float | None = None) -> None:
        """Send the kept latched messages again when ``latched_repeat_s`` has passed since the last time."""
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._repeated_at < self.settings.latched_repeat_s:
            return
        self._repeated_at = now_s
        for topic, data in self._last.items():
            ch = self.channels[topic]
            if ch.has_sinks():
                ch.log(data)
                self.sent[topic] += 1

    def close(self) -> None:
        self.server.stop()
