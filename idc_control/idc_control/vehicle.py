"""Ego vehicle model F_ego (seed paper eq. 3, Table I) and the action scaling of the networks.

State ``x = [p_x, p_y, v_lon, v_lat, phi, omega]`` (map frame, CG; m, m, m/s, m/s, rad, rad/s), control
``u = [delta, a]`` (front-wheel angle [rad], acceleration [m/s^2]). The dynamic bicycle model with linear
tyres is discretized in the semi-implicit form of Ge et al., which stays stable down to standstill: the
lateral velocity and yaw rate are solved implicitly, so ``v_lon = 0`` needs no special case.

:func:`ego_step` is written once with operations numpy arrays and torch tensors share, so the tracker
and the simulated car (numpy, one state) and training (torch, batches, differentiable) evaluate the same
expression.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from idc_planning.path import array_module
from idc_planning.settings import setting

STATE_NAMES = ("p_x", "p_y", "v_lon", "v_lat", "phi", "omega")
CONTROL_NAMES = ("delta", "a")


@dataclass(frozen=True)
class VehicleParams:
    """Ego parameters (paper Table I) and actuator limits."""

    k_f: float = setting(-155495.0, lt=0.0, doc="front axle cornering stiffness [N/rad]")
    k_r: float = setting(-155495.0, lt=0.0, doc="rear axle cornering stiffness [N/rad]")
    l_f: float = setting(1.19, gt=0.0, doc="CG to front axle [m]")
    l_r: float = setting(1.46, gt=0.0, doc="CG to rear axle [m]")
    mass: float = setting(1520.0, gt=0.0, doc="mass [kg]")
    i_z: float = setting(2640.0, gt=0.0, doc="yaw moment of inertia [kg m^2]")
    length: float = setting(4.8, gt=0.0, doc="body length [m]")
    width: float = setting(2.0, gt=0.0, doc="body width [m]")
    delta_max: float = setting(0.4, gt=0.0, le=0.8, doc="front-wheel angle limit [rad]")
    a_min: float = setting(-3.0, lt=0.0, doc="strongest commanded deceleration [m/s^2]")
    a_max: float = setting(1.5, gt=0.0, doc="strongest commanded acceleration [m/s^2]")

    @property
    def wheelbase(self) -> float:
        return self.l_f + self.l_r


def ego_step_terms(px, py, v, vy, phi, w, delta, a, p: VehicleParams, dt: float, cos, sin) -> tuple:
    """F_ego (eq. 3) on the state's components; ``cos``/``sin`` of the caller's algebra (numpy, torch, casadi)."""
    m, iz, kf, kr, lf, lr = p.mass, p.i_z, p.k_f, p.k_r, p.l_f, p.l_r
    c, s = cos(phi), sin(phi)
    return (
        px + dt * (v * c - vy * s),
        py + dt * (v * s + vy * c),
        v + dt * (a + vy * w),
        (m * v * vy + dt * ((lf * kf - lr * kr) * w - kf * delta * v - m * v * v * w)) / (m * v - dt * (kf + kr)),
        phi + dt * w,
        (-iz * w * v - dt * ((lf * kf - lr * kr) * vy - lf * kf * delta * v))
        / (dt * (lf * lf * kf + lr * lr * kr) - iz * v),
    )


def ego_step(x: Any, u: Any, p: VehicleParams, dt: float = 0.1, reverse: bool = False) -> Any:
    """One step of F_ego (eq. 3) for states ``x`` (..., 6) and controls ``u`` (..., 2); numpy or torch.

    Unless ``reverse``, the longitudinal speed is kept >= 0: a brake command stops the car, it does not
    drive it backwards (eq. 3 itself would; the policy must not learn to reverse out of a conflict).
    """
    xp = array_module(x)
    px, py, v, vy, phi, w = (x[..., i] for i in range(6))
    terms = list(ego_step_terms(px, py, v, vy, phi, w, u[..., 0], u[..., 1], p, dt, xp.cos, xp.sin))
    if not reverse:
        terms[2] = xp.clip(terms[2], 0.0, None)
    return xp.stack(terms, -1)


@dataclass(frozen=True)
class ActionScaling:
    """Network output ``n`` in [-1, 1]^2 <-> physical control ``u = scale * n + offset``.

    Defaults follow the authors' code: delta = 0.4 n1 [rad], a = 2.25 n2 - 0.75 (so -3 .. 1.5 m/s^2).
    """

    scale: tuple[float, float] = (0.4, 2.25)
    offset: tuple[float, float] = (0.0, -0.75)
    if TYPE_CHECKING:  # set by __post_init__, not dataclass fields at run time
        _scale: np.ndarray = field(init=False)
        _offset: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_scale", np.asarray(self.scale, dtype=float))
        object.__setattr__(self, "_offset", np.asarray(self.offset, dtype=float))

    @classmethod
    def from_vehicle(cls, p: VehicleParams) -> "ActionScaling":
        return cls((p.delta_max, 0.5 * (p.a_max - p.a_min)), (0.0, 0.5 * (p.a_max + p.a_min)))

    def to_physical(self, n: Any) -> Any:
        if array_module(n) is np:
            return n * self._scale + self._offset
        from .encoder import _as_tensor

        return n * _as_tensor(self._scale, n) + _as_tensor(self._offset, n)

    def to_normalized(self, u: Any) -> Any:
        return (np.asarray(u) - np.asarray(self.offset)) / np.asarray(self.scale)

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.offset) - np.asarray(self.scale)

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.offset) + np.asarray(self.scale)
