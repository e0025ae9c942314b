"""The tracker node told to require a SHA-256 manifest (``manifest_file``): it starts only with a listed model,
keeps its model when a task switch asks for an unlisted one, and the parameter cannot be changed at run time."""

import shutil

import pytest
import rclpy
from rclpy.parameter import Parameter
from std_msgs.msg import String

from idc_control.checkpoint import MANIFEST, CheckpointError, manifest_text, shipped_model

pytestmark = pytest.mark.ros


@pytest.fixture
def models(tmp_path):
    """A models folder with the shipped left and right models; its manifest lists only left.pt."""
    for task in ("left", "right"):
        shutil.copy(shipped_model(task), tmp_path / f"{task}.pt")
    (tmp_path / MANIFEST).write_text(manifest_text([tmp_path / "left.pt"], tmp_path))
    return tmp_path


@pytest.fixture
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def _tracker(context, models, task: str, manifest: str):
    from idc_control.tracker_node import TrackerNode

    return TrackerNode(
        context=context,
        parameter_overrides=[
            Parameter("models_dir", value=str(models)),
            Parameter("task", value=task),
            Parameter("manifest_file", value=manifest),
        ],
    )


def test_the_tracker_node_runs_only_models_its_manifest_lists(context, models):
    manifest = str(models / MANIFEST)
    with pytest.raises(CheckpointError, match=r"right\.pt: SHA-256 [0-9a-f]{64} is not in the manifest"):
        _tracker(context, models, "right", manifest)
    free = _tracker(context, models, "right", "")  # the same file without a manifest: it was the manifest
    assert free.task == "right"
    free.destroy_node()

    node = _tracker(context, models, "left", manifest)
    try:
        before = node.tracker
        node._on_task(String(data="right"))
        assert node.task == "left" and node.tracker is before
        result = node.set_parameters([Parameter("manifest_file", value="")])[0]
        assert not result.successful and node.get_parameter("manifest_file").value == manifest
    finally:
        node.destroy_node()
