"""The one checkpoint loader: it never runs code from a file, names the file in one line for anything it refuses,
and checks a SHA-256 manifest; the shipped models load through it and are listed in theirs."""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import pytest
import torch

from idc_control.checkpoint import (
    MANIFEST,
    CheckpointError,
    load_file,
    load_policy,
    manifest_text,
    plain_data,
    read_checkpoint,
    read_manifest,
    read_meta,
    save_checkpoint,
    save_file,
    shipped_model,
    write_checkpoint,
)
from idc_control.situation import TaskContext
from idc_control.tracker import load_tracker
from idc_planning.resources import config_dir, resolve_config
from idc_planning.scenario import load_scenario

SC = load_scenario(resolve_config("crossroad"))
MODELS = config_dir() / "models"
SHIPPED = MODELS / MANIFEST


class _Payload:
    """Unpickling this would create ``marker``: what a malicious checkpoint does to run code."""

    def __init__(self, marker) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _refusal(call, path, match: str) -> CheckpointError:
    """``call()`` raises one CheckpointError line that starts with ``path`` and matches ``match``, with no
    exception from torch chained to it (a CLI prints it as one line)."""
    with pytest.raises(CheckpointError, match=match) as info:
        call()
    msg = str(info.value)
    assert msg.startswith(f"{path}:") and "\n" not in msg, msg
    assert info.value.__cause__ is None and (info.value.__context__ is None or info.value.__suppress_context__)
    return info.value


@pytest.fixture
def malicious(tmp_path):
    """Files that would run ``touch marker`` if unpickled: raw pickles (protocols 2 and 5), a torch.save zip,
    and a real checkpoint whose metadata carries the payload."""
    marker = tmp_path / "marker"
    files = {}
    for proto in (2, 5):
        files[f"raw{proto}"] = tmp_path / f"raw{proto}.pt"
        files[f"raw{proto}"].write_bytes(pickle.dumps({"meta": _Payload(marker)}, protocol=proto))
    files["zip"] = tmp_path / "zip.pt"
    torch.save({"meta": _Payload(marker)}, files["zip"])
    good = torch.load(shipped_model("left"), weights_only=True)
    files["inside"] = tmp_path / "left.pt"
    torch.save({**good, "meta": {**good["meta"], "note": _Payload(marker)}}, files["inside"])
    return marker, files


def test_a_pickle_that_would_run_code_is_refused_and_never_runs(malicious, tmp_path):
    marker, files = malicious
    ctx = TaskContext(SC, "left")
    for name, path in files.items():
        for call in (
            lambda p=path: load_file(p),
            lambda p=path: read_meta(p),
            lambda p=path: load_policy(p, ctx),
            lambda p=path: load_tracker(p, SC, "left"),
        ):
            err = _refusal(call, path, "unreadable checkpoint|would run Python code")
            if name in ("zip", "inside", "raw2"):  # a pickle torch can parse: the object it would build is named
                assert "would run Python code (posix.system)" in str(err)
    assert not marker.exists()
    fn, args = _Payload(marker).__reduce__()  # what an unpickler would call: the payload is real
    fn(*args)
    assert marker.exists()


def test_a_manifest_refuses_an_unlisted_file_before_reading_it(malicious, tmp_path):
    marker, files = malicious
    manifest = tmp_path / MANIFEST
    shutil.copy(shipped_model("left"), tmp_path / "listed.pt")
    manifest.write_text(manifest_text([tmp_path / "listed.pt"], tmp_path))
    assert load_tracker(tmp_path / "listed.pt", SC, "left", manifest=manifest).ctx.task == "left"
    for path in files.values():
        _refusal(lambda p=path: load_tracker(p, SC, "left", manifest=manifest), path, "is not in the manifest")
    assert not marker.exists()
    # one changed byte (a weight, the file still a valid checkpoint) is refused; so is another shipped model
    data = read_checkpoint(tmp_path / "listed.pt")
    data["actor"]["net.0.bias"][0] += 1e-6
    write_checkpoint(tmp_path / "changed.pt", data)
    assert load_tracker(tmp_path / "changed.pt", SC, "left").ctx.task == "left"
    _refusal(
        lambda: load_tracker(tmp_path / "changed.pt", SC, "left", manifest=manifest),
        tmp_path / "changed.pt",
        "SHA-256 [0-9a-f]{64} is not in the manifest",
    )
    _refusal(
        lambda: load_policy(shipped_model("right"), TaskContext(SC, "right"), manifest=manifest),
        shipped_model("right"),
        "not in the manifest",
    )


def test_a_bad_manifest_is_named_with_its_line(tmp_path):
    ckpt = shipped_model("left")
    bad = tmp_path / "bad.sha256"
    bad.write_text(f"# comment\n{'0' * 64}  left.pt\nnot a digest  left.pt\n")
    _refusal(lambda: load_file(ckpt, manifest=bad), bad, r":3: not '<sha256 hex>  <file>'")
    empty = tmp_path / "empty.sha256"
    empty.write_text("# nothing\n")
    _refusal(lambda: read_manifest(empty), empty, "lists no file")
    _refusal(lambda: load_file(ckpt, manifest=tmp_path / "none"), tmp_path / "none", "no such manifest")


@pytest.mark.parametrize("kind", ["truncated", "head", "empty", "garbage", "text", "list", "no_meta", "dir"])
def test_files_that_are_not_checkpoints_are_refused_naming_the_file(tmp_path, kind):
    blob = shipped_model("left").read_bytes()
    path = tmp_path / f"{kind}.pt"
    match = {"list": "holds a list", "no_meta": "no metadata", "dir": "not a file"}.get(kind, "unreadable checkpoint")
    if kind == "truncated":
        path.write_bytes(blob[: len(blob) - 200])
    elif kind == "head":
        path.write_bytes(blob[:64])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "text":
        path.write_text("model: left\n")
    elif kind == "list":
        torch.save([torch.zeros(2)], path)
    elif kind == "no_meta":
        torch.save({"actor": {}}, path)
    else:
        path.mkdir()
    _refusal(lambda: load_tracker(path, SC, "left"), path, match)


def test_checkpoints_of_another_task_or_without_a_contract_are_refused(tmp_path):
    _refusal(
        lambda: load_tracker(shipped_model("right"), SC, "left"), shipped_model("right"), "trained for task 'right'"
    )
    data = read_checkpoint(shipped_model("left"))
    del data["meta"]["observation"]["names"], data["meta"]["hidden"]
    write_checkpoint(tmp_path / "partial.pt", data)
    _refusal(
        lambda: load_tracker(tmp_path / "partial.pt", SC, "left"),
        tmp_path / "partial.pt",
        "metadata lacks hidden, observation.names",
    )


def test_the_shipped_models_are_safe_listed_and_load_through_the_manifest():
    listed = read_manifest(SHIPPED)
    assert sorted(listed.values()) == sorted(p.name for p in MODELS.glob("*.pt")), (
        "update it: cd config/models && sha256sum *.pt (after a # comment line) > MANIFEST.sha256"
    )
    for task in SC.task_names:
        tracker = load_tracker(shipped_model(task), SC, task, manifest=SHIPPED)
        assert tracker.ctx.task == task
    for path in MODELS.glob("sac_*.pt"):
        assert read_meta(path, manifest=SHIPPED)["algorithm"]
    # candidates are kept to continue training, not to drive: not listed
    for path in (MODELS / "candidates").glob("*.pt"):
        assert read_meta(path)["format"]
        with pytest.raises(CheckpointError, match="not in the manifest"):
            read_meta(path, manifest=SHIPPED)


def test_a_trained_model_survives_a_save_and_load(tmp_path):
    tracker = load_tracker(shipped_model("left"), SC, "left")  # its encoder settings come from the checkpoint
    ctx, policy = tracker.ctx, tracker.policy
    save_checkpoint(tmp_path / "again.pt", policy.actor, policy.critic, policy.meta)
    again = load_policy(tmp_path / "again.pt", ctx)
    assert again.meta == policy.meta
    for a, b in ((policy.actor, again.actor), (policy.critic, again.critic)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = np.random.default_rng(1).normal(size=(5, ctx.layout.dim))
    np.testing.assert_array_equal(again.actor_np(obs), policy.actor_np(obs))
    np.testing.assert_array_equal(again.critic_np(obs), policy.critic_np(obs))


def test_saved_files_hold_only_plain_data(tmp_path):
    rng = np.random.default_rng(7)
    state = {
        "rng": rng.bit_generator.state,
        "buffer": {"ego": np.arange(6, dtype=np.float32).reshape(2, 3), "size": np.int64(2)},
        "opt": torch.optim.Adam([torch.nn.Parameter(torch.zeros(3))]).state_dict(),
        "betas": (0.9, 0.99),
    }
    save_file(tmp_path / "state.pt", state)
    back = load_file(tmp_path / "state.pt", "training state")
    np.testing.assert_array_equal(back["buffer"]["ego"].numpy(), state["buffer"]["ego"])
    assert back["buffer"]["size"] == 2 and type(back["buffer"]["size"]) is int and back["betas"] == (0.9, 0.99)
    resumed = np.random.default_rng()
    resumed.bit_generator.state = back["rng"]
    np.testing.assert_array_equal(resumed.random(4), rng.random(4))
    with pytest.raises(TypeError, match=r"checkpoint\['meta'\]\['fn'\]: builtins.function is not plain data"):
        plain_data({"meta": {"fn": lambda: 0}})
    assert not (tmp_path / "bad.pt").exists()


def test_a_training_state_is_read_safely_and_checked(tmp_path, malicious):
    from idc_training.train import read_state

    marker, files = malicious
    _refusal(lambda: read_state(files["zip"]), files["zip"], "would run Python code")
    assert not marker.exists()
    save_file(tmp_path / "state.pt", {"learner": {}, "buffer": {"ego": np.ones((2, 6), np.float32)}})
    _refusal(
        lambda: read_state(tmp_path / "state.pt"),
        tmp_path / "state.pt",
        "not a training state .it lacks rng, torch_rng, wall_time_s, task, geometry_hash",
    )


def test_evaluate_refuses_a_malicious_checkpoint_in_one_line(malicious, tmp_path, capsys):
    from idc_training.cli import main

    marker, files = malicious
    rc = main(
        [
            "evaluate",
            "--task",
            "left",
            "--episodes",
            "1",
            "--checkpoint",
            str(files["zip"]),
            "--out",
            str(tmp_path / "eval"),
        ]
    )
    err = capsys.readouterr().err.strip()
    errors = [line for line in err.splitlines() if "error" in line.lower() or "Traceback" in line]
    assert rc == 2 and errors == [err.splitlines()[-1]], err  # the progress bar, then one line
    assert errors[0].startswith(f"error: {files['zip']}: refused: loading it would run Python code"), err
    assert not marker.exists()


def test_resume_refuses_a_state_that_holds_other_objects(tmp_path):
    """A ``state.pt`` with numpy arrays pickled as numpy objects (not tensors) is not read: the run says so and
    how to continue from its policy."""
    from idc_training.config import make_config
    from idc_training.train import train

    torch.save({"learner": {}, "buffer": {"ego": np.zeros((2, 6), np.float32)}, "task": "left"}, tmp_path / "state.pt")
    cfg = make_config("quick", {"batch_size": 32, "horizon": 5, "compile": False, "threads": 1})
    _refusal(
        lambda: train(SC, "left", cfg, tmp_path, resume=True, progress=False),
        tmp_path / "state.pt",
        r"would run Python code \(numpy.*--init-from .*model.pt$",
    )
