"""Checkpoints that carry the train/serve contract (DESIGN.md).

A checkpoint holds actor and critic weights plus what is needed to use them correctly: the observation
layout (names and scales), scenario name and geometry hash, task, network sizes, action scaling, and the
training configuration. :func:`load_policy` refuses one that does not match the scenario and task.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .networks import Actor, Critic, NumpyMLP
from .situation import TaskContext

FORMAT = "idc-checkpoint/1"


class CheckpointError(ValueError):
    """The checkpoint is unreadable or does not match the scenario/task it is used for."""


def contract(ctx: TaskContext, hidden: tuple[int, ...], scaling) -> dict[str, Any]:
    return {"format": FORMAT, "observation": ctx.describe(), "hidden": list(hidden),
            "action_scale": list(scaling.scale), "action_offset": list(scaling.offset)}


def check_contract(meta: dict, ctx: TaskContext, source: str, same_geometry: bool = True) -> None:
    """Raise :class:`CheckpointError` naming what differs between ``meta`` and ``ctx``.

    ``same_geometry=False`` accepts another scenario geometry hash (the layout and scaling must still match):
    only for initialising a training run from weights trained on an earlier version of the scenario.
    """
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{source}: not an IDC checkpoint (format {meta.get('format')!r}, expected {FORMAT!r})")
    obs = meta["observation"]
    want = ctx.describe()
    for key, label in (("scenario", "scenario"), ("geometry_hash", "scenario geometry hash"), ("task", "task")):
        if obs[key] != want[key] and (same_geometry or key != "geometry_hash"):
            raise CheckpointError(
                f"{source}: trained for {label} {obs[key]!r}, but this tracker runs {label} {want[key]!r}")
    walls = obs.get("yield_walls", [])  # checkpoints from before yield walls: none
    if walls != want["yield_walls"] and same_geometry:
        raise CheckpointError(
            f"{source}: trained with yield walls for {walls or 'no route'}, but this tracker shows them for "
            f"{want['yield_walls'] or 'no route'} (scenario tasks.{ctx.task}.yield_to, encoder yield_wall)")
    if obs["names"] != want["names"]:
        diff = next((i for i, (a, b) in enumerate(zip(obs["names"], want["names"])) if a != b),
                    min(len(obs["names"]), len(want["names"])))
        raise CheckpointError(
            f"{source}: observation layout differs at entry {diff} (checkpoint has {len(obs['names'])} entries, "
            f"this configuration {len(want['names'])}); retrain or use the matching encoder settings")
    if not np.allclose(obs["scale"], want["scale"]):
        raise CheckpointError(f"{source}: observation scaling differs from this configuration")


@dataclass
class Policy:
    """Loaded actor and critic (torch modules and numpy mirrors) with the checkpoint metadata."""

    actor: Actor
    critic: Critic
    actor_np: NumpyMLP
    critic_np: NumpyMLP
    meta: dict


def save_checkpoint(path: str | Path, actor: Actor, critic: Critic, meta: dict, extra: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"meta": meta, "actor": actor.state_dict(), "critic": critic.state_dict(), **(extra or {})}, tmp)
    tmp.replace(path)  # atomic: a stopped run never leaves half a checkpoint


def _read(path: Path) -> dict:
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a corrupt file
        raise CheckpointError(f"{path}: unreadable checkpoint ({exc})") from exc
    if not isinstance(data, dict) or "meta" not in data:
        raise CheckpointError(f"{path}: not an IDC checkpoint")
    return data


def read_checkpoint(path: str | Path) -> dict:
    """The whole checkpoint dictionary (``meta`` and the weights); :class:`CheckpointError` if unreadable."""
    return _read(Path(path))


def read_meta(path: str | Path) -> dict:
    """The checkpoint's metadata (contract and training config) without building networks."""
    return _read(Path(path))["meta"]


def fill_modules(path: str | Path, data: dict, modules: dict[str, torch.nn.Module]) -> None:
    """Load ``data[key]`` into each module of ``modules`` and set it to eval mode; :class:`CheckpointError`
    if the weights do not fit the declared networks."""
    try:
        for key, module in modules.items():
            module.load_state_dict(data[key])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the declared network ({exc})") from exc
    for module in modules.values():
        module.eval()


def load_policy(path: str | Path, ctx: TaskContext, same_geometry: bool = True) -> Policy:
    """Load and validate a checkpoint for ``ctx``; raises :class:`CheckpointError` with the reason.
    ``same_geometry``: see :func:`check_contract`."""
    path = Path(path)
    data = _read(path)
    meta = data["meta"]
    check_contract(meta, ctx, str(path), same_geometry)
    hidden = tuple(meta["hidden"])
    actor, critic = Actor(ctx.layout.dim, hidden), Critic(ctx.layout.dim, hidden)
    fill_modules(path, data, {"actor": actor, "critic": critic})
    return Policy(actor, critic, NumpyMLP(actor.net, "tanh"), NumpyMLP(critic.net, "softplus"), meta)
