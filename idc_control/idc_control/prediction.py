"""Prediction model F_pred of the surrounding vehicles (seed paper eq. 4, Table II).

Constant speed and constant turn rate; the turn rate is ``v * curvature`` inside the junction box and
zero outside, with the curvature of each slot's route from the scenario geometry
(:meth:`Scenario.turn_radius_m`: on the paper's crossroad v/26.875 for left and -v/15.625 for right
turners). Numpy or torch; :func:`predict_others` is its compiled (numba) twin for the shield, one state at a time
(tested equal to :func:`predict_horizon`).
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb

from idc_planning.path import array_module
from idc_planning.scenario import Scenario


def predict_step(others: Any, curvature: Any, scenario: Scenario, dt: float = 0.1) -> Any:
    """Advance vehicle slots ``others`` (..., M, 4) = [x, y, v, phi] by ``dt`` [s]."""
    xp = array_module(others)
    x, y, v, phi = (others[..., i] for i in range(4))
    jx, jy = scenario.spec.junction.x_range_m, scenario.spec.junction.y_range_m
    inside = (x >= jx[0]) & (x <= jx[1]) & (y >= jy[0]) & (y <= jy[1])
    omega = xp.where(inside, v * curvature, v * 0.0)
    return xp.stack([x + dt * v * xp.cos(phi), y + dt * v * xp.sin(phi), v, phi + dt * omega], -1)


def slow_down(others: Any, decel: Any, dt: float = 0.1) -> Any:
    """Slots ``others`` (..., M, 4) with each speed lowered by ``decel`` (M,) [m/s^2] over ``dt`` [s], not below
    zero: a pessimistic variant of F_pred for vehicles that may brake (``decel`` 0: unchanged). ``decel`` is of
    the same array module, dtype and device as ``others``."""
    xp = array_module(others)
    v = others[..., 2]
    return xp.stack([others[..., 0], others[..., 1], v - xp.minimum(v, dt * decel), others[..., 3]], -1)


def speed_up(others: Any, accel: Any, v_max: float, dt: float = 0.1) -> Any:
    """Slots ``others`` (..., M, 4) with each moving vehicle's speed raised by ``accel`` (M,) [m/s^2] over ``dt``
    [s] up to ``v_max`` [m/s] (a faster one keeps its speed): a pessimistic variant of F_pred for priority traffic
    that may speed up towards the ego, as a queue does that starts at green. Standing slots (placeholders, a car
    waiting at red) stay. ``accel`` is of the same array module, dtype and device as ``others``."""
    xp = array_module(others)
    v = others[..., 2]
    faster = xp.maximum(v, (v + dt * accel).clip(max=v_max))
    return xp.stack([others[..., 0], others[..., 1], xp.where(v > 0, faster, v), others[..., 3]], -1)


def predict_horizon(others: Any, curvature: Any, scenario: Scenario, steps: int, dt: float = 0.1) -> Any:
    """Slots ``others`` (..., M, 4) rolled ``steps`` times with F_pred: (steps + 1, ..., M, 4), index 0 = now."""
    xp = array_module(others)
    out = [others]
    for _ in range(steps):
        out.append(predict_step(out[-1], curvature, scenario, dt))
    return xp.stack(out)


@nb.njit(cache=True)
def predict_others(others, curvature, x_lo, x_hi, y_lo, y_hi, dt, out):
    """F_pred (eq. 4) over ``out.shape[0] - 1`` steps: constant speed, turning at ``v * curvature`` only while
    inside the junction box [x_lo, x_hi] x [y_lo, y_hi]; slots (M, 4) -> ``out`` (n+1, M, 4)."""
    for m in range(others.shape[0]):
        x, y, v, phi = others[m, 0], others[m, 1], others[m, 2], others[m, 3]
        turn = v * curvature[m] * dt
        out[0, m, 0], out[0, m, 1], out[0, m, 2], out[0, m, 3] = x, y, v, phi
        for k in range(1, out.shape[0]):
            inside = x_lo <= x <= x_hi and y_lo <= y <= y_hi
            x += dt * v * math.cos(phi)
            y += dt * v * math.sin(phi)
            if inside:
                phi += turn
            out[k, m, 0], out[k, m, 1], out[k, m, 2], out[k, m, 3] = x, y, v, phi
