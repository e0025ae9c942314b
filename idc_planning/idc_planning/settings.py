"""Typed, validated settings built from plain mappings (YAML, ROS parameters, CLI).

One mechanism for every configuration object of the stack (scenario, planner, tracker, training):
a frozen dataclass declares the fields with type hints; optional bounds and a description live in the
field metadata (see :func:`setting`). :func:`from_mapping` builds the dataclass from a mapping and
rejects, with the file and the dotted key, unknown keys, missing keys, wrong types and values out of
range. Nested dataclasses, ``tuple[X, ...]``, ``dict[str, X]``, ``Literal`` and ``X | None`` are
supported.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Mapping, TypeVar

import yaml

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


class SettingsError(ValueError):
    """A configuration value is missing, unknown, mistyped or out of range.

    The message names the source (file), the dotted key and what was expected.
    """

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        super().__init__(f"{source}: {key or '<root>'}: {message}")


def setting(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with optional numeric bounds and a description (with units)."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "doc": doc}
    if isinstance(default, (list, dict, set)):
        raise TypeError("use a tuple or a default_factory-free immutable default")
    return dataclasses.field(default=default, metadata=meta)


def describe(cls: type) -> dict[str, dict[str, Any]]:
    """Field name -> {type, default, doc, bounds} for ``--help`` texts and ROS parameter declarations."""
    hints = typing.get_type_hints(cls)
    out: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(cls):
        default = None if f.default is dataclasses.MISSING else f.default
        out[f.name] = {"type": hints[f.name], "default": default, **dict(f.metadata)}
    return out


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, source, key)
            except SettingsError as exc:
                errors.append(str(exc))
        raise SettingsError(source, key, f"expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            raise SettingsError(source, key, f"expected one of {list(args)}, got {value!r}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise SettingsError(source, key, f"expected a mapping ({tp.__name__}), got {value!r}")
        return from_mapping(tp, value, source=source, prefix=key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise SettingsError(source, key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise SettingsError(source, key, f"expected a list of {len(args)} items, got {value!r}")
        return tuple(_convert(v, a, source, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise SettingsError(source, key, f"expected a mapping, got {value!r}")
        kt, vt = args
        return types.MappingProxyType(
            {_convert(k, kt, source, key): _convert(v, vt, source, f"{key}.{k}") for k, v in value.items()}
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise SettingsError(source, key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingsError(source, key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingsError(source, key, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise SettingsError(source, key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise SettingsError(source, key, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported settings type {tp!r} at {key}")


def _check_bounds(value: Any, meta: Mapping[str, Any], source: str, key: str) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    checks = (
        ("ge", lambda b: value >= b, ">="),
        ("gt", lambda b: value > b, ">"),
        ("le", lambda b: value <= b, "<="),
        ("lt", lambda b: value < b, "<"),
    )
    for name, ok, symbol in checks:
        bound = meta.get(name)
        if bound is not None and not ok(bound):
            raise SettingsError(source, key, f"expected a value {symbol} {bound}, got {value!r}")


def from_mapping(cls: type[T], data: Mapping[str, Any], *, source: str = "<settings>", prefix: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, validating every key.

    Raises:
        SettingsError: naming ``source`` and the dotted key for an unknown, missing, mistyped or
            out-of-range value.
    """
    if not isinstance(data, Mapping):
        raise SettingsError(source, prefix, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        raise SettingsError(source, _join(prefix, unknown[0]), f"unknown key; expected one of {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise SettingsError(source, key, f"missing key (expected {_type_name(hints[name])})")
            continue
        value = _convert(data[name], hints[name], source, key)
        _check_bounds(value, f.metadata, source, key)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except SettingsError:
        raise
    except (ValueError, TypeError) as exc:
        raise SettingsError(source, prefix, str(exc)) from exc


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file; a syntax error becomes a :class:`SettingsError` naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SettingsError(str(path), "", f"cannot read file: {exc.strerror}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else ""
        raise SettingsError(str(path), where, f"invalid YAML: {exc}") from exc


#: Keys of a ROS parameter file that apply to every node in every namespace.
WILDCARD_SECTIONS = ("/**", "**")


def node_parameters(data: Any, node: str, *, source: str = "<parameters>") -> Any:
    """The parameters a ROS parameter file gives the node named ``node``, as one nested mapping.

    A ROS parameter file maps node names to ``{ros__parameters: {...}}``. The sections that apply to a node of
    that name in any namespace are merged in file order (later keys win, as rcl does): ``/**``, ``**``,
    ``/**/<node>``, ``<node>`` and ``/<node>``. Sections of other nodes are skipped. ``data`` without any
    ``ros__parameters`` section is returned as it is (a bare mapping of the settings).

    Raises:
        SettingsError: ``data`` has node sections but none of them applies to ``node``, or a matching
            section's ``ros__parameters`` is not a mapping.
    """
    if not isinstance(data, Mapping):
        return data
    sections = {k: v for k, v in data.items() if isinstance(v, Mapping) and "ros__parameters" in v}
    if not sections:
        return data
    names = {*WILDCARD_SECTIONS, node, f"/{node}", f"/**/{node}"}
    merged: dict[str, Any] = {}
    matched = False
    for key, section in sections.items():
        if str(key) not in names:
            continue
        matched = True
        params = section["ros__parameters"] or {}
        if not isinstance(params, Mapping):
            raise SettingsError(source, f"{key}.ros__parameters", f"expected a mapping, got {params!r}")
        _merge_into(merged, params)
    if not matched:
        raise SettingsError(
            source,
            "",
            f"no section for node {node!r}: expected '/**:' or '{node}:' with "
            f"ros__parameters, found {sorted(map(str, sections))}",
        )
    return merged


def _merge_into(target: dict[str, Any], update: Mapping[str, Any]) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping):
            if not isinstance(target.get(key), dict):
                target[key] = {}
            _merge_into(target[key], value)
        else:
            target[key] = value


def to_mapping(obj: Any) -> Any:
    """Plain-Python (YAML/JSON-ready) form of a settings dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (tuple, list)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_mapping(v) for k, v in obj.items()}
    return obj
