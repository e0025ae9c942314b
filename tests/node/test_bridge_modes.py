"""One bridge node class per mode: :func:`BridgeNode` reads ``mode`` and builds that class; a class started with
the other mode, or an unknown mode, is refused before any CAN bus is opened (python-can's Bus is recorded)."""

from __future__ import annotations

import uuid

import can
import pytest
import rclpy
from rclpy.parameter import Parameter

from idc_bridge.bridge_node import NODES, BridgeNode, CarBridgeNode, SimBridgeNode

pytestmark = pytest.mark.ros


@pytest.fixture
def ctx(monkeypatch):
    opened = []

    def record(*args, **kwargs):
        opened.append(kwargs)
        raise AssertionError("a bus was opened")

    monkeypatch.setattr(can, "Bus", record)
    c = rclpy.Context()
    rclpy.init(context=c)
    yield c
    rclpy.shutdown(context=c)
    assert opened == []


def _start(cls, ctx, mode: str):
    return cls(context=ctx, namespace=f"/m{uuid.uuid4().hex[:8]}", parameter_overrides=[Parameter("mode", value=mode)])


def test_each_mode_has_its_class():
    assert NODES == {"car": CarBridgeNode, "simulation": SimBridgeNode}
    assert CarBridgeNode.MODE == "car" and SimBridgeNode.MODE == "simulation"


@pytest.mark.parametrize(
    "cls, mode, says",
    [
        (SimBridgeNode, "car", "SimBridgeNode runs mode 'simulation', got 'car'"),
        (CarBridgeNode, "simulation", "CarBridgeNode runs mode 'car', got 'simulation'"),
        (BridgeNode, "sim", "parameter mode: expected 'simulation' or 'car', got 'sim'"),
    ],
)
def test_a_mode_the_class_does_not_run_is_refused_before_any_bus(ctx, cls, mode, says):
    with pytest.raises(ValueError, match=says):
        _start(cls, ctx, mode)
