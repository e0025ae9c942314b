"""Settings dataclasses as ROS parameters: declared with type, range and description; read back validated.

A nested dataclass field ``speed.default_mps`` becomes the parameter ``speed.default_mps`` (a nested
mapping in the YAML parameter file). ``float | None`` fields are declared as doubles where a negative
value means "not set". Reading goes through :func:`settings.from_mapping`, so a bad value gives the same
message as a bad YAML key elsewhere.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Literal

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

from .settings import SettingsError, describe, from_mapping

UNSET = -1.0


def _leaves(cls: type, prefix: str = "", owner_default: Any = None):
    """(dotted name, type, metadata) of every leaf field; a nested dataclass's defaults are those of the instance
    its owner holds (``TrackerInputQos().task`` is latched, whatever ``TopicQos()`` says)."""
    for name, info in describe(cls).items():
        tp = info["type"]
        if owner_default is not None:
            info = {**info, "default": getattr(owner_default, name)}
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            yield from _leaves(tp, f"{prefix}{name}.", info["default"])
        else:
            yield f"{prefix}{name}", tp, info


def _ros_default(tp: Any, default: Any) -> Any:
    args = typing.get_args(tp)
    if type(None) in args:
        return UNSET if default is None else default
    if typing.get_origin(tp) is tuple:
        return list(default) if default is not None else []
    return default


def declare_settings(node, cls: type, prefix: str = "", defaults: dict | None = None, read_only: bool = True) -> None:
    """Declare every leaf field of ``cls`` as a parameter of ``node`` (typed, ranged, documented).

    The settings are read once into a frozen dataclass at start-up, so by default the parameters are read-only:
    a later ``set_parameters`` is refused instead of answering successful and changing nothing."""
    defaults = defaults or {}
    for name, tp, info in _leaves(cls):
        d = ParameterDescriptor(description=info.get("doc") or name, read_only=read_only)
        # unwrap ``X | None`` only: the args of a Literal are its values, not types
        base = [a for a in typing.get_args(tp) if a is not type(None)] if type(None) in typing.get_args(tp) else [tp]
        if type(None) in typing.get_args(tp):
            d.description += " (negative = not set)"
        if typing.get_origin(base[0]) is Literal:
            d.additional_constraints = f"one of {list(typing.get_args(base[0]))}"
        # ROS ranges are inclusive; an exclusive bound (gt/lt) is used where there is no inclusive one
        # (from_mapping still rejects the bound itself). The metadata always holds all four keys, so
        # ``info.get("ge", info.get("gt"))`` would never fall back.
        lo = info["ge"] if info.get("ge") is not None else info.get("gt")
        hi = info["le"] if info.get("le") is not None else info.get("lt")
        if base[0] is float and lo is not None and hi is not None and type(None) not in typing.get_args(tp):
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        if base[0] is int and lo is not None and hi is not None:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        value = defaults.get(name, _ros_default(tp, info["default"]))
        node.declare_parameter(prefix + name, value, d)


def read_settings(node, cls: type, prefix: str = ""):
    """Build ``cls`` from the node's parameters; raises SettingsError naming the parameter."""
    flat: dict[str, Any] = {}
    for name, tp, _ in _leaves(cls):
        value = node.get_parameter(prefix + name).value
        if type(None) in typing.get_args(tp) and isinstance(value, (int, float)) and value < 0:
            value = None
        if typing.get_origin(tp) is tuple and value is not None:
            value = list(value)
        flat[name] = value
    nested: dict[str, Any] = {}
    for dotted, value in flat.items():
        parts = dotted.split(".")
        cur = nested
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = value
    # the prefix keeps the message naming the parameter as given (``gate.max_jerk_mps3``, not ``max_jerk_mps3``)
    return from_mapping(cls, nested, source=f"parameters of node {node.get_name()}", prefix=prefix.rstrip("."))


def refuse_unknown_parameters(node) -> None:
    """Raise :class:`SettingsError` naming the first parameter given to ``node`` (parameter file, ``-p`` or
    ``parameter_overrides``) that it never declared: a misspelt key would otherwise be ignored silently.

    Call after every declaration. Reads the overrides rclpy collected for this node (``_parameter_overrides``:
    the file sections that matched the node's name and namespace, then the constructor's overrides)."""
    given = getattr(node, "_parameter_overrides", None)
    if given is None:  # an rclpy without the attribute: nothing can be checked, say so rather than pass silently
        raise RuntimeError("rclpy.node.Node has no _parameter_overrides: cannot check for unknown parameters")
    unknown = sorted(name for name in given if not node.has_parameter(name))
    if unknown:
        known = sorted(node.list_parameters([], 0).names)
        raise SettingsError(
            f"parameters of node {node.get_fully_qualified_name()}",
            unknown[0],
            f"unknown parameter{' (and ' + ', '.join(unknown[1:]) + ')' if unknown[1:] else ''}; "
            f"expected one of {known}",
        )


def freeze_parameters(node, on_refused=None) -> None:
    """Refuse every later change of ``node``'s parameters (declared ones, rclpy's own ``use_sim_time``, and
    undeclared names): the node reads them at start-up only. ``on_refused(name, reason)`` is called for each
    refused parameter (to count and report it); the refusal is also logged as a warning.

    Call at the end of the node's constructor: rclpy runs set-parameter callbacks for declarations too."""

    def reason_for(name: str) -> str:
        return (
            f"parameter {name!r} of {node.get_fully_qualified_name()} is read at start-up only; "
            "restart the node with the new value"
        )

    def pre_set(params):  # runs before rclpy's read-only and declared checks: sees every attempt
        for p in params:
            reason = reason_for(p.name)
            node.get_logger().warning(f"refused to set {p.name}={_short(p.value)}: {reason}", throttle_duration_sec=1.0)
            if on_refused is not None:
                on_refused(p.name, reason)
        return params

    def on_set(params):
        names = ", ".join(p.name for p in params)
        return SetParametersResult(successful=False, reason=reason_for(names))

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
