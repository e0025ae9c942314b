"""Checkpoints that carry the train/serve contract (docs/ARCHITECTURE.md).

A checkpoint holds actor and critic weights plus what is needed to use them correctly: the observation
layout (names and scales), scenario name and geometry hash, task, network sizes, action scaling, and the
training configuration. :func:`load_policy` refuses one that does not match the scenario and task.

Every checkpoint and training state is read by :func:`load_file`, which cannot run code from the file: it unpickles
only tensors and plain data (numbers, strings, lists, tuples, dicts; ``torch.load(weights_only=True)``), and
:func:`write_checkpoint` stores nothing else. A SHA-256 manifest (``config/models/MANIFEST.sha256``, the format of
``sha256sum``) lists the files approved to drive; given one, the loaders refuse any file whose digest it lacks.
"""

from __future__ import annotations

import hashlib
import io
import re
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .networks import Actor, Critic, NumpyMLP
from .situation import TaskContext

FORMAT = "idc-checkpoint/1"
#: The manifest of the shipped models, next to them in ``config/models/``.
MANIFEST = "MANIFEST.sha256"


def shipped_model(task: str, kind: str = "idc") -> Path:
    """The model shipped for ``task`` under ``config/models/``: ``<task>.pt`` (IDC) or ``sac_<task>.pt`` (SAC)."""
    from idc_planning.resources import config_dir

    prefix = {"idc": "", "sac": "sac_"}.get(kind)
    if prefix is None:
        raise ValueError(f"no shipped model of kind {kind!r}; expected idc or sac")
    return config_dir("idc_control") / "models" / f"{prefix}{task}.pt"


class CheckpointError(ValueError):
    """The checkpoint is unreadable or does not match the scenario/task it is used for."""


def contract(ctx: TaskContext, hidden: tuple[int, ...], scaling) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "observation": ctx.describe(),
        "hidden": list(hidden),
        "action_scale": list(scaling.scale),
        "action_offset": list(scaling.offset),
    }


_CONTRACT = ("hidden", "action_scale", "action_offset")  # what contract() writes besides format and observation
_OBSERVATION = ("scenario", "task", "names", "scale", "geometry_hash")


def _check_identity(meta: dict, want: dict, source: str) -> None:
    """:class:`CheckpointError` unless ``meta`` is an IDC checkpoint for the scenario and task of ``want``
    (a :meth:`TaskContext.describe`)."""
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{source}: not an IDC checkpoint (format {meta.get('format')!r}, expected {FORMAT!r})")
    obs = meta.get("observation")
    lacking = [k for k in _CONTRACT if k not in meta] + (
        [f"observation.{k}" for k in _OBSERVATION if k not in obs] if isinstance(obs, dict) else ["observation"]
    )
    if lacking or not isinstance(obs, dict):  # obs not a dict: "observation" is lacking
        raise CheckpointError(f"{source}: not an IDC checkpoint (its metadata lacks {', '.join(lacking)})")
    for key in ("scenario", "task"):
        if obs[key] != want[key]:
            raise CheckpointError(
                f"{source}: trained for {key} {obs[key]!r}, but this tracker runs {key} {want[key]!r}"
            )


def check_contract(meta: dict, ctx: TaskContext, source: str, same_geometry: bool = True) -> None:
    """Raise :class:`CheckpointError` naming what differs between ``meta`` and ``ctx``.

    ``same_geometry=False`` accepts another scenario geometry hash (the layout and scaling must still match):
    only for initialising a training run from weights trained on an earlier version of the scenario.
    """
    want = ctx.describe()
    _check_identity(meta, want, source)
    obs = meta["observation"]
    if obs["names"] != want["names"]:  # before the hash: a changed layout also changes the task's hash
        diff = next(
            (i for i, (a, b) in enumerate(zip(obs["names"], want["names"])) if a != b),
            min(len(obs["names"]), len(want["names"])),
        )
        name = lambda names: repr(names[diff]) if diff < len(names) else "nothing"  # noqa: E731
        raise CheckpointError(
            f"{source}: observation layout differs at entry {diff} ({name(obs['names'])} in the checkpoint, "
            f"{name(want['names'])} here; checkpoint has {len(obs['names'])} entries, this configuration "
            f"{len(want['names'])}); retrain or use the matching encoder settings"
        )
    if obs["geometry_hash"] != want["geometry_hash"] and same_geometry:
        raise CheckpointError(
            f"{source}: trained for scenario geometry hash {obs['geometry_hash']!r}, but this "
            f"tracker runs scenario geometry hash {want['geometry_hash']!r}"
        )
    walls = obs.get("yield_walls", [])  # checkpoints from before yield walls: none
    if walls != want["yield_walls"] and same_geometry:
        raise CheckpointError(
            f"{source}: trained with yield walls for {walls or 'no route'}, but this tracker shows them for "
            f"{want['yield_walls'] or 'no route'} (scenario tasks.{ctx.task}.yield_to, encoder yield_wall)"
        )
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
    write_checkpoint(path, {"meta": meta, "actor": actor.state_dict(), "critic": critic.state_dict(), **(extra or {})})


def write_checkpoint(path: str | Path, data: dict) -> None:
    """Write a whole checkpoint dictionary (``meta`` and state dicts) to ``path``: :func:`save_file`."""
    save_file(path, data)


def save_file(path: str | Path, data: dict) -> None:
    """Write ``data`` (a checkpoint or training state) to ``path`` atomically, as plain data (:func:`plain_data`)
    that :func:`load_file` reads back."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(plain_data(data), tmp)
    tmp.replace(path)  # atomic: a stopped run never leaves half a checkpoint


_SCALARS = (str, int, float, bool, type(None))


def plain_data(value: Any, where: str = "checkpoint") -> Any:
    """``value`` as only what :func:`load_file` accepts: tensors, numbers, strings, None, lists, tuples and dicts
    (string or integer keys). Numpy arrays become tensors, numpy scalars Python numbers; anything else is a
    ``TypeError`` naming its place (``where``), raised before a file is written that could not be read back."""
    if isinstance(value, torch.Tensor):
        return value.detach()
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, _SCALARS):
        return value
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, (str, int))]
        if bad:
            raise TypeError(f"{where}: key {bad[0]!r} is not a string or an integer")
        out = {k: plain_data(v, f"{where}[{k!r}]") for k, v in value.items()}
        if not isinstance(value, OrderedDict):
            return out
        ordered = OrderedDict(out)  # a module's state dict, with its version record
        metadata = getattr(value, "_metadata", None)
        if isinstance(metadata, dict):  # an attribute OrderedDict does not declare
            vars(ordered)["_metadata"] = plain_data(metadata, f"{where}._metadata")
        return ordered
    if isinstance(value, (list, tuple)):
        items = [plain_data(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    raise TypeError(
        f"{where}: {type(value).__module__}.{type(value).__qualname__} is not plain data "
        "(tensors, numbers, strings, lists, tuples, dicts)"
    )


def file_digest(data: bytes) -> str:
    """The SHA-256 digest of ``data`` (hex)."""
    return hashlib.sha256(data).hexdigest()


_MANIFEST_LINE = re.compile(r"([0-9a-fA-F]{64}) [ *](.+)")


def read_manifest(path: str | Path) -> dict[str, str]:
    """The digests of a manifest (lines ``<sha256 hex>  <file name>``, as ``sha256sum`` writes them; blank lines
    and ``#`` comments skipped) mapped to their file names. :class:`CheckpointError` names the file and line of
    anything else."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such manifest") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable manifest ({exc})") from None
    digests: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = _MANIFEST_LINE.fullmatch(line)
        if m is None:
            raise CheckpointError(f"{path}:{n}: not '<sha256 hex>  <file>': {line[:80]!r}")
        digests[m.group(1).lower()] = m.group(2)
    if not digests:
        raise CheckpointError(f"{path}: the manifest lists no file")
    return digests


def manifest_text(files: list[Path], root: Path) -> str:
    """A manifest of ``files`` (names relative to ``root``), in the format :func:`read_manifest` reads and
    ``sha256sum -c`` checks from ``root``."""
    return "".join(f"{file_digest(f.read_bytes())}  {f.relative_to(root).as_posix()}\n" for f in sorted(files))


def _refusal(exc: BaseException, what: str) -> str:
    """Why torch could not (or would not) read a file, in one line."""
    text = str(exc)
    glob = re.search(r"GLOBAL ([\w.]+)", text)
    if glob:
        return f"refused: loading it would run Python code ({glob.group(1)}); only tensors and plain data are read"
    if "central directory" in text or "zip archive" in text:
        return f"unreadable {what}: not a complete zip archive (truncated, or another kind of file)"
    if isinstance(exc, EOFError):
        return f"unreadable {what}: empty or truncated"
    operand = re.search(r"Unsupported operand (\d+)", text)
    if operand:
        return f"unreadable {what}: not written by torch.save (pickle opcode {operand.group(1)})"
    first = text.strip().splitlines()[0][:160] if text.strip() else ""
    return f"unreadable {what}: {type(exc).__name__}{': ' + first if first else ''}"


def load_file(
    path: str | Path,
    what: str = "checkpoint",
    manifest: str | Path | None = None,
    map_location: str | torch.device = "cpu",
) -> dict:
    """The dictionary saved at ``path`` by :func:`write_checkpoint` (or a training state), read without running
    any code from the file: ``torch.load(weights_only=True)`` builds only tensors and plain data.

    With ``manifest`` (see :func:`read_manifest`) the file's SHA-256 digest must be listed in it; the digest is
    taken of the very bytes that are loaded. Anything wrong (missing, unreadable, truncated, a pickle that would
    build other objects, not a dictionary, not in the manifest) is one :class:`CheckpointError` line that starts
    with the path. ``what`` names the kind of file in those lines.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such {what}")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file, so not a {what}")
    source: Path | io.BytesIO = path
    if manifest is not None:
        try:
            blob = path.read_bytes()
        except OSError as exc:
            raise CheckpointError(f"{path}: unreadable {what} ({exc.strerror or exc})") from None
        digest = file_digest(blob)
        if digest not in read_manifest(manifest):
            raise CheckpointError(f"{path}: SHA-256 {digest} is not in the manifest {manifest}; refused")
        source = io.BytesIO(blob)  # load the bytes that were hashed, not the file a second time
    try:
        with warnings.catch_warnings():  # torch warns about the pickle protocol of a foreign file
            warnings.simplefilter("ignore")
            data = torch.load(source, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a corrupt or refused file
        raise CheckpointError(f"{path}: {_refusal(exc, what)}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: not an IDC {what} (it holds a {type(data).__name__}, not a dictionary)")
    return data


def _read(path: Path, manifest: str | Path | None = None) -> dict:
    data = load_file(path, "checkpoint", manifest)
    if not isinstance(data.get("meta"), dict):
        raise CheckpointError(f"{path}: not an IDC checkpoint (no metadata)")
    return data


def read_checkpoint(path: str | Path, manifest: str | Path | None = None) -> dict:
    """The whole checkpoint dictionary (``meta`` and the weights); :class:`CheckpointError` if unreadable or
    (with ``manifest``) not listed in the manifest."""
    return _read(Path(path), manifest)


def read_meta(path: str | Path, manifest: str | Path | None = None) -> dict:
    """The checkpoint's metadata (contract and training config) without building networks."""
    return _read(Path(path), manifest)["meta"]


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


def load_policy(
    path: str | Path, ctx: TaskContext, same_geometry: bool = True, manifest: str | Path | None = None
) -> Policy:
    """Load and validate a checkpoint for ``ctx``; raises :class:`CheckpointError` with the reason.
    ``same_geometry``: see :func:`check_contract`; ``manifest``: see :func:`load_file`."""
    path = Path(path)
    return checked_policy(_read(path, manifest), ctx, str(path), same_geometry)


def checked_policy(data: dict, ctx: TaskContext, source: str, same_geometry: bool = True) -> Policy:
    """The policy of a checkpoint dictionary already read (:func:`read_checkpoint`) from ``source``, after
    :func:`check_contract`: one read of the file serves both its metadata and its weights."""
    check_contract(data["meta"], ctx, source, same_geometry)
    return _policy(Path(source), data, data["meta"], ctx)


def _policy(path: Path, data: dict, meta: dict, ctx: TaskContext) -> Policy:
    """Actor and critic of the checked checkpoint ``data`` with numpy mirrors."""
    hidden = tuple(meta["hidden"])
    actor, critic = Actor(ctx.layout.dim, hidden), Critic(ctx.layout.dim, hidden)
    fill_modules(path, data, {"actor": actor, "critic": critic})
    return Policy(actor, critic, NumpyMLP(actor.net, "tanh"), NumpyMLP(critic.net, "softplus"), meta)


def widen_inputs(state: dict, old_names: list[str], new_names: list[str]) -> dict:
    """``state`` (a module's state dict) for an observation ``new_names`` that holds every entry of ``old_names``:
    each input layer (a ``*0.weight`` whose columns start with the observation; trailing columns such as a Q
    network's action stay last) gets its observation columns moved to their new places by name and zero
    columns for the new entries, so that the module computes what it did. :class:`CheckpointError` if an
    entry was lost."""
    new_index = {n: i for i, n in enumerate(new_names)}
    lost = [n for n in old_names if n not in new_index]
    if lost:
        raise CheckpointError(
            f"this configuration's observation lacks {lost[:4]} ({len(lost)} entries): "
            "only entries may be added to widen a checkpoint"
        )
    cols = torch.as_tensor([new_index[n] for n in old_names])
    out, n_old, n_new = dict(state), len(old_names), len(new_names)
    for key, w in state.items():
        if not (key == "0.weight" or key.endswith(".0.weight")) or w.dim() != 2 or w.shape[1] < n_old:
            continue
        wide = torch.zeros(w.shape[0], n_new + w.shape[1] - n_old, dtype=w.dtype)
        wide[:, cols] = w[:, :n_old]
        wide[:, n_new:] = w[:, n_old:]
        out[key] = wide
    return out


def _interest_groups(slots: list[str]) -> list[dict]:
    """The interested groups (``{"route", "count"}`` in order) of a list of slot routes (red-light slots
    dropped)."""
    groups: list[dict] = []
    for route in slots:
        if route == "red":
            continue
        if groups and groups[-1]["route"] == route:
            groups[-1]["count"] += 1
        else:
            groups.append({"route": route, "count": 1})
    return groups


def widen_checkpoint(data: dict, ctx: TaskContext, source: str) -> tuple[dict, list[str]]:
    """``data`` (a whole checkpoint: ``meta`` and state dicts) for ``ctx``'s observation, which may hold more
    entries than the checkpoint's (a task that watches one more route); returns it and the added entry names.

    Every state dict's input layers are widened by :func:`widen_inputs` (new entries at zero weight: the
    networks compute what they did), the metadata gets ``ctx``'s names, slots and the new entries' scales and
    records the old names in ``widened_from``. Scenario and task must match; the old entries keep their scales
    (:func:`check_contract` compares them) and the geometry hash is left as it was (see
    :func:`rehash_widened`). :class:`CheckpointError` names what does not fit.
    """
    meta = data["meta"]
    want = ctx.describe()
    _check_identity(meta, want, source)
    obs = meta["observation"]
    added = [n for n in want["names"] if n not in set(obs["names"])]
    if obs["names"] == want["names"]:
        return data, added
    out = dict(data)
    try:
        for key, state in data.items():
            if key != "meta" and isinstance(state, dict):
                out[key] = widen_inputs(state, obs["names"], want["names"])
    except CheckpointError as exc:
        raise CheckpointError(f"{source}: {exc}") from None
    scale = np.asarray(want["scale"], float)  # the new entries' scales; the old ones are checked by check_contract
    scale[[want["names"].index(n) for n in obs["names"]]] = obs["scale"]
    out["meta"] = {
        **meta,
        "observation": {**obs, "names": want["names"], "scale": scale.tolist(), "slots": want["slots"]},
        "widened_from": obs["names"],
    }
    return out, added


def rehash_widened(data: dict, ctx: TaskContext, source: str) -> dict:
    """A checkpoint widened by :func:`widen_checkpoint` bound to ``ctx``'s task geometry hash, so that
    :func:`load_policy` (the tracker, evaluation) accepts it.

    Only if the checkpoint's own hash is the hash of this scenario's task with the checkpoint's former interested
    groups: the task has gained watched routes and nothing else changed. Otherwise (another road geometry,
    another task definition) :class:`CheckpointError`: such weights may only start a training run
    (``train --init-from``).
    """
    meta = data["meta"]
    obs = meta["observation"]
    want = ctx.describe()
    former = meta.get("widened_from")
    if former is None or obs["geometry_hash"] == want["geometry_hash"]:
        return data
    former_slots = [
        head.rstrip("0123456789")
        for head, _, field in (n.partition(".") for n in former)
        if field == "x" and head[-1:].isdigit()
    ]
    expected = ctx.scenario.task_geometry_hash(ctx.task, _interest_groups(former_slots))
    if obs["geometry_hash"] != expected:
        raise CheckpointError(
            f"{source}: trained for scenario geometry hash {obs['geometry_hash']!r}, which is not this scenario's "
            f"task {ctx.task!r} with its former interested groups ({expected!r}): the geometry changed, not only "
            "the watched routes; retrain, or start a run from it with `train --init-from`"
        )
    return {**data, "meta": {**meta, "observation": {**obs, "geometry_hash": want["geometry_hash"]}}}


def load_policy_widened(path: str | Path, ctx: TaskContext) -> tuple[Policy, list[str]]:
    """Load a checkpoint as the start of a training run for ``ctx`` whose observation may have gained entries
    (e.g. a task that watches one more route); returns the policy and the names of the new entries.

    Every entry of the checkpoint's layout must still be in ``ctx``'s, with the same scale; the input layers
    are widened by :func:`widen_checkpoint` (new entries at zero weight), so that the networks compute exactly
    what they did before until training teaches them the new inputs. Scenario, task and network sizes must
    match; the geometry hash and yield walls may differ (as for ``load_policy(..., same_geometry=False)``).
    :class:`CheckpointError` names what does not fit.
    """
    path = Path(path)
    data, added = widen_checkpoint(_read(path), ctx, str(path))
    check_contract(data["meta"], ctx, str(path), same_geometry=False)
    return _policy(path, data, data["meta"], ctx), added
