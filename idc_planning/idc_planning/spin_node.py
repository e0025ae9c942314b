"""Running a node as a console script: start, refuse bad configuration with one clear line, spin, shut down.

Shared by every ``*_node.py`` main of the stack.
"""

from __future__ import annotations

import sys
from typing import Callable

import rclpy
from rclpy.node import Node

from .settings import SettingsError


def run_node(factory: Callable[[], Node], name: str, args: list[str] | None = None,
             refused: tuple[type[BaseException], ...] = ()) -> int:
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
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
