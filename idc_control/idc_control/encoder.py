"""The observation the networks see (seed paper Sec. V.B.2): :func:`encode` (numpy or torch, batched) turns a
:class:`~idc_control.situation.Situation` into the scaled observation ``s = [ego, others, ref, preview]``, laid
out as :class:`~idc_control.situation.ObservationLayout` names it; :func:`ref_errors` is the path query it and
the MPC share; :func:`slots_in_ego_frame` the ego-frame slots. The tracker's compiled twin is
:class:`idc_control.observation_kernels.CandidateObserver`, tested equal.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from idc_planning.path import PathArrays, array_module, project
from idc_planning.scenario import wrap_angle

from .situation import EGO_FEATURES

if TYPE_CHECKING:
    from .situation import Situation, TaskContext


def _gather_heading_ahead(arrays: PathArrays, path_index: Any, segment: Any, distance: float) -> Any:
    xp = array_module(arrays.s)
    ds = arrays.s[path_index, 1] - arrays.s[path_index, 0]
    n = arrays.s.shape[-1]
    if xp is np:
        ahead = np.clip(segment + np.round(distance / ds).astype(int), 0, n - 1)
    else:
        ahead = xp.clamp(segment + xp.round(distance / ds).long(), 0, n - 1)
    return arrays.heading[path_index, ahead]


def ref_errors(ego: Any, arrays: PathArrays, path_index: Any, segment: Any):
    """Path query at the ego position: (delta_p, delta_phi, delta_v, query). Batched, numpy or torch."""
    q = project(ego[..., :2], segment, arrays, path_index)
    delta_p = q.lateral_error
    delta_phi = wrap_angle(ego[..., 4] - q.heading)
    delta_v = ego[..., 2] - q.speed
    return delta_p, delta_phi, delta_v, q


def encode(ctx: TaskContext, sit: Situation, arrays: PathArrays, ref: tuple | None = None) -> Any:
    """Scaled observation (..., D) of a (batched) situation; numpy or torch, differentiable in torch.

    ``ref`` may pass the :func:`ref_errors` of ``sit`` when the caller has them already.
    """
    xp = array_module(sit.ego)
    ego = sit.ego
    dp, dphi, dv, _ = ref if ref is not None else ref_errors(ego, arrays, sit.path_index, sit.segment)
    feat = [ego[..., 2], ego[..., 3], ego[..., 5], ego[..., 0], ego[..., 1], ego[..., 4]]  # v_lon v_lat omega x y phi
    ego_feat = xp.stack([feat[i] for i in EGO_FEATURES[ctx.settings.frame]], -1)
    batch_shape = ego.shape[:-1]
    slots = sit.others if ctx.settings.frame == "map" else slots_in_ego_frame(ctx, ego, sit.others)
    others = slots.reshape(*batch_shape, -1)
    preview = [
        wrap_angle(_gather_heading_ahead(arrays, sit.path_index, sit.segment, d) - ego[..., 4])
        for d in ctx.settings.preview_m
    ]
    parts = [ego_feat, others, xp.stack([dp, dphi, dv] + preview, -1)]
    obs = xp.concatenate(parts, -1) if xp is np else xp.cat(parts, -1)
    return obs * (ctx.layout.scale if xp is np else _as_tensor(ctx.layout.scale, obs))


def slots_in_ego_frame(ctx: TaskContext, ego: Any, others: Any) -> Any:
    """Slots (..., M, 4) ``[x, y, v, phi]`` of the map frame as ``[dx, dy, v, dphi]`` of the ego's frame (ahead,
    left [m], speed [m/s], heading minus the ego's [rad]); an empty slot (within ``ctx.empty_slot_radius_m`` of
    its placeholder) becomes ``ctx.empty_slot_ego_frame``. numpy or torch (differentiable)."""
    xp = array_module(ego)
    torch_like = xp is not np
    ph = ctx.slots.placeholder_xy if not torch_like else _as_tensor(ctx.slots.placeholder_xy, others)
    empty_row = ctx.empty_slot_ego_frame if not torch_like else _as_tensor(ctx.empty_slot_ego_frame, others)
    phi = ego[..., 4:5]
    c, s = xp.cos(phi), xp.sin(phi)
    dx, dy = others[..., 0] - ego[..., 0:1], others[..., 1] - ego[..., 1:2]
    rel = xp.stack([c * dx + s * dy, c * dy - s * dx, others[..., 2], wrap_angle(others[..., 3] - phi)], -1)
    off = others[..., :2] - ph
    empty = (off[..., 0] ** 2 + off[..., 1] ** 2 < ctx.empty_slot_radius_m**2)[..., None]
    return xp.where(empty, empty_row, rel)


_TENSORS: dict = {}


def _as_tensor(a: np.ndarray, like: Any) -> Any:
    """``a`` as a tensor of ``like``'s dtype and device, converted once and cached. The cache holds ``a`` itself:
    an id is only unique while its object lives (a freed array's id was reused by another: wrong shapes)."""
    key = (id(a), like.dtype, like.device)
    hit = _TENSORS.get(key)
    if hit is None or hit[0] is not a:
        import torch

        hit = _TENSORS[key] = (a, torch.as_tensor(a, dtype=like.dtype, device=like.device))
    return hit[1]
