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

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from .settings import describe, from_mapping

UNSET = -1.0


def _leaves(cls: type, prefix: str = ""):
    for name, info in describe(cls).items():
        tp = info["type"]
        if dataclasses.is_dataclass(tp):
            yield from _leaves(tp, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", tp, info


def _ros_default(tp: Any, default: Any) -> Any:
    args = typing.get_args(tp)
    if type(None) in args:
        return UNSET if default is None else default
    if typing.get_origin(tp) is tuple:
        return list(default) if default is not None else []
    return default


def declare_settings(node, cls: type, prefix: str = "", defaults: dict | None = None) -> None:
    """Declare every leaf field of ``cls`` as a parameter of ``node`` (typed, ranged, documented)."""
    defaults = defaults or {}
    for name, tp, info in _leaves(cls):
        d = ParameterDescriptor(description=info.get("doc") or name)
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
    return from_mapping(cls, nested, source=f"parameters of node {node.get_name()}")
