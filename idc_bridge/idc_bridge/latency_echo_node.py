"""ROS 2 node ``latency_echo``: the bare rclpy round trip the closed loop compares its own latency with.

``role: source`` publishes a std_msgs/Header on ``latency/ping`` at ``rate_hz`` (``frame_id`` = a sequence
number) and, for every ping that comes back on ``latency/pong``, the round trip on ``latency/round_trip_ms``
(std_msgs/Float64, wall time from publishing the ping to the pong's callback [ms]); ``role: echo`` publishes
every ping it receives, unchanged, on ``latency/pong``. Two hops, as the bridge's ``/clock`` tick -> tracker
-> command, without the tracker's computation. Same QoS as the stack's state topics (reliable, depth 1).
"""

from __future__ import annotations

import time

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Header

from idc_planning.spin_node import run_node

QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
ROLES = ("source", "echo")


class LatencyEchoNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("latency_echo", **kwargs)
        self.declare_parameter("role", "echo", ParameterDescriptor(description=f"one of {list(ROLES)}", read_only=True))
        self.declare_parameter(
            "rate_hz", 20.0, ParameterDescriptor(description="source: pings per second [Hz]", read_only=True)
        )
        role, rate = self.get_parameter("role").value, self.get_parameter("rate_hz").value
        if role not in ROLES:
            raise ValueError(f"parameter role: expected one of {list(ROLES)}, got {role!r}")
        if not 0.0 < rate <= 1000.0:
            raise ValueError(f"parameter rate_hz: expected 0 < rate_hz <= 1000, got {rate}")
        self.count = 0
        self.sent: dict[str, float] = {}
        if role == "source":
            self.pub = self.create_publisher(Header, "latency/ping", QOS)
            self.pub_rtt = self.create_publisher(Float64, "latency/round_trip_ms", 10)
            self.create_subscription(Header, "latency/pong", self._pong, QOS)
            self.create_timer(1.0 / rate, self._ping)
        else:
            self.pub = self.create_publisher(Header, "latency/pong", QOS)
            self.create_subscription(Header, "latency/ping", self.pub.publish, QOS)

    def _ping(self) -> None:
        self.count += 1
        key = str(self.count)
        self.sent = {k: v for k, v in self.sent.items() if int(k) > self.count - 100}  # lost pings are forgotten
        self.pub.publish(Header(stamp=self.get_clock().now().to_msg(), frame_id=key))
        self.sent[key] = time.perf_counter()  # after publishing, as the bridge times its tick

    def _pong(self, msg: Header) -> None:
        sent = self.sent.pop(msg.frame_id, None)
        if sent is not None:
            self.pub_rtt.publish(Float64(data=(time.perf_counter() - sent) * 1e3))


def main(args: list[str] | None = None) -> int:
    return run_node(LatencyEchoNode, "latency_echo", args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
