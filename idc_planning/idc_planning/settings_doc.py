"""The parameter reference ``docs/PARAMETERS.md``, generated from the settings dataclasses.

Every configuration object of the stack is a frozen dataclass whose fields carry their bounds and a
description (:func:`idc_planning.settings.setting`). This module walks those dataclasses, nested ones included,
and writes one table row per leaf setting: dotted key, type, default, range, description (units in brackets).
Defaults are those of the instance the owner uses (``TrainConfig().encoder`` holds the quick preset's encoder,
not ``EncoderSettings()``).

Regenerate after changing a setting::

    python -m idc_planning.settings_doc --out docs/PARAMETERS.md

The catalogue names classes by ``module:Class`` strings and imports them on demand, so this module (in the
bottom package) does not depend on the packages above it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import math
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Literal, Mapping

from .settings import describe

REGENERATE = "python -m idc_planning.settings_doc --out docs/PARAMETERS.md"


@dataclass(frozen=True)
class Section:
    """One block of the reference: a settings class, where it is set, and the key prefix it appears under."""

    title: str
    where: str
    target: str  # "module:Class"
    prefix: str = ""


CATALOGUE: tuple[Section, ...] = (
    Section(
        "Planner node", "`config/planner.yaml` (ROS parameters of `planner`)", "idc_planning.planner:PlannerSettings"
    ),
    Section(
        "Planner node: input QoS",
        "ROS parameters of `planner`, under `qos` (docs/TOPICS.md)",
        "idc_planning.qos:PlannerInputQos",
        "qos.",
    ),
    Section(
        "Tracker node", "`config/tracker.yaml` (ROS parameters of `tracker`)", "idc_control.tracker:TrackerSettings"
    ),
    Section(
        "Tracker node: garbage collector", "`config/tracker.yaml`, under `gc`", "idc_control.realtime:GcSettings", "gc."
    ),
    Section(
        "Tracker node: input QoS",
        "ROS parameters of `tracker`, under `qos` (docs/TOPICS.md)",
        "idc_planning.qos:TrackerInputQos",
        "qos.",
    ),
    Section(
        "Bridge node: CAN bus",
        "`config/bridge.yaml` and `config/vehicle_sim.yaml`, under `can`",
        "idc_bridge.can_interface:CanBusSettings",
        "can.",
    ),
    Section(
        "Bridge node: CAN mapping (DBC messages and signals)",
        "`config/bridge.yaml` and `config/vehicle_sim.yaml`, under `mapping`",
        "idc_bridge.can_interface:CanMapping",
        "mapping.",
    ),
    Section(
        "Bridge node: ego-state fusion",
        "`config/bridge.yaml`, under `fusion`",
        "idc_bridge.fusion:FusionSettings",
        "fusion.",
    ),
    Section(
        "Bridge node: command gate",
        "`config/bridge.yaml`, under `gate`",
        "idc_bridge.command_gate:GateSettings",
        "gate.",
    ),
    Section(
        "Bridge node: lock-step episode (simulation mode)",
        "`config/bridge.yaml` (ROS parameters of `bridge`)",
        "idc_bridge.lockstep:LockStepSettings",
    ),
    Section(
        "Bridge node: input QoS",
        "ROS parameters of `bridge`, under `qos` (docs/TOPICS.md)",
        "idc_planning.qos:BridgeInputQos",
        "qos.",
    ),
    Section(
        "Simulated car (vehicle_sim node)",
        "`config/vehicle_sim.yaml`, under `sim`",
        "idc_bridge.vehicle_sim:SimSettings",
        "sim.",
    ),
    Section("Visualization (viz node)", "`config/viz.yaml` (ROS parameters of `viz`)", "idc_bridge.viz:VizSettings"),
    Section(
        "Visualization (viz node): input QoS",
        "ROS parameters of `viz`, under `qos` (docs/TOPICS.md)",
        "idc_bridge.viz:VizInputQos",
        "qos.",
    ),
    Section("Scenario file", "`config/scenarios/<name>.yaml`", "idc_planning.scenario:ScenarioSpec"),
    Section("Vehicle model (F_ego)", "code (`idc_control.vehicle.VehicleParams`)", "idc_control.vehicle:VehicleParams"),
    Section(
        "Stage-cost weights",
        "code (`idc_control.cost.CostWeights`; training picks a preset by `cost_preset`)",
        "idc_control.cost:CostWeights",
    ),
    Section(
        "GEP training",
        "`python -m idc_training train --config FILE.yaml` (quick preset defaults)",
        "idc_training.config:TrainConfig",
    ),
    Section("SAC baseline", "`python -m idc_training train-sac --config FILE.yaml`", "idc_training.sac:SACSettings"),
    Section(
        "Imitation of the MPC", "`python -m idc_training imitate` options", "idc_training.imitate:ImitationSettings"
    ),
    Section("MPC baseline (Ipopt)", "code (`idc_control.mpc.MPCSettings`)", "idc_control.mpc:MPCSettings"),
    Section(
        "Rule-based baseline (A* + PID)",
        "code (`idc_training.rule_based.RuleSettings`)",
        "idc_training.rule_based:RuleSettings",
    ),
    Section(
        "Exp. 3: several trained egos",
        "code (`idc_training.multi_ego.MultiEgoSettings`)",
        "idc_training.multi_ego:MultiEgoSettings",
    ),
    Section(
        "Safety scenario suite grid",
        "code (`idc_training.safety_cases.SuiteGrid`)",
        "idc_training.safety_cases:SuiteGrid",
    ),
)


@dataclass(frozen=True)
class Row:
    key: str
    type: str
    default: str
    range: str
    doc: str


def resolve(target: str) -> type:
    """The class named ``module:Class``."""
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def type_name(tp: Any) -> str:
    """A short, YAML-minded name of a field type: ``float``, ``[float, float]``, ``list of int``, ``one of a, b``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin is Literal:
        return "one of " + ", ".join(str(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {type_name(args[0])}"
        return "[" + ", ".join(type_name(a) for a in args) + "]"
    if origin is dict:
        return f"map {type_name(args[0])} -> {type_name(args[1])}"
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def value_text(value: Any) -> str:
    """A default as it would be written in YAML."""
    if value is dataclasses.MISSING:
        return "required"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:g}" if abs(value) >= 1e-4 or value == 0 else f"{value:.0e}"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(value_text(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {value_text(v)}" for k, v in value.items()) + "}"
    if dataclasses.is_dataclass(value):
        return type(value).__name__
    return str(value)


def range_text(meta: Mapping[str, Any]) -> str:
    """``[lo, hi]``, ``(lo, hi]``, ``>= lo`` ... from the field's bounds; empty without bounds."""
    lo = (meta.get("ge"), "[") if meta.get("ge") is not None else (meta.get("gt"), "(")
    hi = (meta.get("le"), "]") if meta.get("le") is not None else (meta.get("lt"), ")")
    if lo[0] is not None and hi[0] is not None:
        return f"{lo[1]}{value_text(float(lo[0]))}, {value_text(float(hi[0]))}{hi[1]}"
    if lo[0] is not None:
        return (">= " if lo[1] == "[" else "> ") + value_text(float(lo[0]))
    if hi[0] is not None:
        return ("<= " if hi[1] == "]" else "< ") + value_text(float(hi[0]))
    return ""


def _element_class(tp: Any) -> tuple[type | None, str]:
    """The dataclass a list or map field holds, and the key suffix its elements get (``[]`` or ``.<name>``)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if (
        origin is tuple
        and len(args) == 2
        and args[1] is Ellipsis
        and isinstance(args[0], type)
        and dataclasses.is_dataclass(args[0])
    ):
        return args[0], "[]."
    if origin is dict and isinstance(args[1], type) and dataclasses.is_dataclass(args[1]):
        return args[1], ".<name>."
    return None, ""


def rows(cls: type, prefix: str = "", instance: Any = None) -> Iterator[Row]:
    """One :class:`Row` per leaf setting of ``cls``, nested dataclasses flattened to dotted keys.

    ``instance`` (default: ``cls()`` where every field has a default) supplies the defaults, so that a nested
    field's default instance is documented rather than its class's own defaults.
    """
    if instance is None:
        try:
            instance = cls()
        except TypeError:
            instance = None
    for name, info in describe(cls).items():
        tp = info["type"]
        field = next(f for f in dataclasses.fields(cls) if f.name == name)
        default = getattr(instance, name) if instance is not None else field.default
        key = prefix + name
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            yield from rows(tp, key + ".", default if dataclasses.is_dataclass(default) else None)
            continue
        element, suffix = _element_class(tp)
        if element is not None:
            yield from rows(element, key + suffix)
            continue
        yield Row(key, type_name(tp), value_text(default), range_text(info), " ".join(str(info.get("doc", "")).split()))


def _cell(text: str) -> str:
    return text.replace("|", "\\|") if text else ""


def render(catalogue: tuple[Section, ...] = CATALOGUE) -> str:
    """The whole reference as Markdown."""
    out = [
        "# Parameter reference",
        "",
        "Generated from the settings dataclasses; do not edit by hand. After changing a setting run",
        f"`{REGENERATE}`.",
        "",
        "One row per setting: the dotted key as written in the YAML file (a nested mapping per dot; `[]` marks",
        "the entries of a list, `<name>` the keys of a map), its type, default, allowed range and description",
        "(units in brackets). Parameters that the nodes declare themselves (`scenario_file`, `task`, `rate_hz`,",
        "timeouts, ...) are listed per node in [ARCHITECTURE.md](ARCHITECTURE.md#nodes).",
        "",
    ]
    for section in catalogue:
        cls = resolve(section.target)
        out += [
            f"## {section.title}",
            "",
            f"Set in {section.where}; class `{section.target.replace(':', '.')}`.",
            "",
            "| key | type | default | range | description |",
            "|---|---|---|---|---|",
        ]
        for row in rows(cls, section.prefix):
            out.append(
                f"| `{row.key}` | {_cell(row.type)} | `{_cell(row.default)}` | {_cell(row.range)} | {_cell(row.doc)} |"
            )
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m idc_planning.settings_doc", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the reference here (default: print it)")
    parser.add_argument("--check", action="store_true", help="exit 1 if --out differs from the generated text")
    args = parser.parse_args(argv)
    text = render()
    if args.out is None:
        sys.stdout.write(text)
        return 0
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is stale; regenerate it with: {REGENERATE}", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
