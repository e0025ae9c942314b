"""Running a node as a console script: start, refuse bad configuration with one clear line, spin, shut down;
and the QoS profile of a subscription from its settings.

Shared by every ``*_node.py`` main of the stack.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .qos import TopicQos
from .settings import SettingsError


def qos_profile(q: TopicQos):
    """The rclpy QoS profile of a :class:`TopicQos` setting (keep last ``depth``)."""
    return QoSProfile(
        depth=q.depth,
        history=HistoryPolicy.KEEP_LAST,
        reliability=ReliabilityPolicy.RELIABLE if q.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q.durability == "transient_local" else DurabilityPolicy.VOLATILE,
    )


def make_executor(context=None):
    """The executor the stack's nodes spin in: rclpy's SingleThreadedExecutor, or with ``IDC_EXECUTOR=events``
    its EventsExecutor (callbacks dispatched from middleware events instead of a wait set rebuilt every cycle).
    The EventsExecutor is still experimental in rclpy, so the default stays the supported one (measurements:
    docs/DESIGN_CHOICES.md)."""
    import os

    if os.environ.get("IDC_EXECUTOR", "single") == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor(context=context)


def spin(executor, context=None, stop=None) -> None:
    """Spin ``executor`` until its context shuts down (or ``stop()`` is true). Spun in bounded slices: the
    EventsExecutor's own ``spin`` does not return to Python, so SIGINT/SIGTERM (rclpy's handlers shut the
    context down) would never end it."""
    while rclpy.ok(context=context) and not (stop is not None and stop()):
        executor.spin_once(timeout_sec=0.2)


def run_node(
    factory: Callable[[], Node], name: str, args: list[str] | None = None, refused: tuple[type[BaseException], ...] = ()
) -> int:
    """Create the node with ``factory`` and spin it; returns the process exit code.

    Configuration errors (bad parameters, missing files, ``refused`` kinds) print
    ``<name>: cannot start: <reason>`` and return 1 instead of a traceback.
    """
    rclpy.init(args=args)
    errors = (SettingsError, FileNotFoundError, KeyError, ValueError, rclpy.exceptions.ParameterException) + refused
    try:
        node = factory()
    except errors as exc:
        print(f"{name}: cannot start: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    executor = make_executor()
    executor.add_node(node)
    try:
        spin(executor)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
