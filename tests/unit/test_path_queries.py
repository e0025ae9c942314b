"""Path queries: projection, signed lateral error, heading error, arc length; numpy and torch share the maths."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from idc_planning.path import Path, heading_from_points, nearest_in_window, project, stack_paths
from idc_planning.scenario import wrap_angle


def straight_path(heading_value: float = 0.0) -> Path:
    """Along +x from (0, 0) to (10, 0), a point every 0.5 m, speed 1 + x/10."""
    x = np.arange(21) * 0.5
    xy = np.stack([x, np.zeros_like(x)], axis=1)
    return Path("p", xy, np.full(21, heading_value), 1.0 + x / 10.0)


def arc_path(radius: float = 10.0, n: int = 2001) -> Path:
    """Quarter circle about the origin, counter-clockwise (a left turn) from (R, 0) to (0, R)."""
    theta = np.linspace(0.0, math.pi / 2, n)
    xy = radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return Path("arc", xy, theta + math.pi / 2, np.full(n, 5.0))


def smooth_path(heading0, amps, freqs, phases, spacing, length, x0=0.0, y0=0.0) -> Path:
    """A random smooth path: curvature = sum of sinusoids, integrated exactly enough at fine resolution."""
    s_fine = np.linspace(0.0, length, int(length / 0.01) + 1)
    kappa = sum(a * np.sin(f * s_fine + ph) for a, f, ph in zip(amps, freqs, phases))
    ds = np.diff(s_fine)
    heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
    y = y0 + np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
    n = int(round(length / spacing)) + 1
    s = np.linspace(0.0, length, n)
    xy = np.stack([np.interp(s, s_fine, x), np.interp(s, s_fine, y)], axis=1)
    return Path("rand", xy, np.interp(s, s_fine, heading), np.linspace(3.0, 9.0, n))


def polyline_distance(path: Path, points: np.ndarray) -> np.ndarray:
    """Brute force: distance of each point to the closest point of any segment."""
    p0 = path.xy[:-1][None]  # (1, S, 2)
    d = path.seg_dir[None]
    rel = points[:, None, :] - p0
    t = np.clip((rel * d).sum(-1), 0.0, path.seg_len[None])
    foot = p0 + d * t[..., None]
    return np.linalg.norm(points[:, None, :] - foot, axis=-1).min(axis=1)


def distance_to_segment(path: Path, seg: np.ndarray, points: np.ndarray) -> np.ndarray:
    p0, d, length = path.xy[seg], path.seg_dir[seg], path.seg_len[seg]
    t = np.clip(((points - p0) * d).sum(-1), 0.0, length)
    return np.linalg.norm(points - (p0 + d * t[:, None]), axis=-1)


# ---------------------------------------------------------------------------------- hand-computed


@pytest.mark.parametrize(
    "point, lateral, foot, s",
    [
        ((5.0, 2.0), 2.0, (5.0, 0.0), 5.0),  # left of the path: positive
        ((5.0, -2.0), -2.0, (5.0, 0.0), 5.0),  # right: negative
        ((5.25, 0.7), 0.7, (5.25, 0.0), 5.25),  # between two points
        ((-3.0, 1.0), 1.0, (0.0, 0.0), 0.0),  # before the start: s clamped, offset from the first segment's line
        ((14.0, -1.0), -1.0, (10.0, 0.0), 10.0),  # beyond the end
        ((0.0, 0.0), 0.0, (0.0, 0.0), 0.0),
        ((10.0, 0.0), 0.0, (10.0, 0.0), 10.0),
    ],
)
def test_straight_path_hand_computed(point, lateral, foot, s):
    p = straight_path()
    q = p.query(np.array(point))
    assert q.lateral_error == pytest.approx(lateral, abs=1e-12)
    np.testing.assert_allclose(q.foot, foot, atol=1e-12)
    assert q.s == pytest.approx(s, abs=1e-12)
    assert q.heading == pytest.approx(0.0, abs=1e-12)
    assert q.speed == pytest.approx(1.0 + s / 10.0, abs=1e-12)  # interpolated along the segment
    assert p.lateral_error(np.array(point)) == pytest.approx(lateral, abs=1e-12)
    assert p.arc_length(np.array(point)) == pytest.approx(s, abs=1e-12)
    np.testing.assert_allclose(p.closest_point(np.array(point)), foot, atol=1e-12)


def test_heading_error_wraps():
    p = straight_path(heading_value=-3.0)
    err = p.heading_error(np.array([5.0, 0.0]), 3.0)
    assert err == pytest.approx(6.0 - 2.0 * math.pi, abs=1e-12)  # about -0.283, not 6.0
    assert -math.pi < err <= math.pi
    assert p.heading_error(np.array([5.0, 0.0]), -3.0) == pytest.approx(0.0, abs=1e-12)
    q = straight_path()
    assert q.heading_error(np.array([5.0, 1.0]), math.pi) == math.pi  # pi stays pi
    assert q.heading_error(np.array([5.0, 1.0]), -math.pi) == math.pi  # -pi maps to pi
    assert q.heading_error(np.array([5.0, 1.0]), 0.3) == pytest.approx(0.3)
    batch = q.heading_error(np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), np.array([0.1, 7.0, -7.0]))
    np.testing.assert_allclose(batch, [0.1, 7.0 - 2 * math.pi, 2 * math.pi - 7.0], atol=1e-12)


def test_path_heading_is_wrapped_and_interpolated_across_pi():
    # a path heading west whose heading data jump from +pi to -pi: queries must not interpolate through 0
    x = -np.arange(5.0)
    xy = np.stack([x, np.zeros(5)], axis=1)
    heading = np.array([math.pi - 0.01, math.pi - 0.005, -math.pi + 0.0, -math.pi + 0.005, -math.pi + 0.01])
    p = Path("w", xy, heading, np.ones(5))
    assert (p.heading > -math.pi).all() and (p.heading <= math.pi).all()
    q = p.query(np.array([-1.5, 0.3]))
    assert abs(wrap_angle(q.heading - math.pi + 0.0025)) < 1e-9  # halfway between pi-0.005 and pi
    assert q.lateral_error == pytest.approx(-0.3)  # facing west, +y is on the right


@pytest.mark.parametrize("phi", [0.05, 0.4, 0.7854, 1.2, 1.52])
@pytest.mark.parametrize("r", [5.0, 9.0, 10.0, 11.5, 14.0])
def test_arc_lateral_error_is_radius_minus_distance(phi, r):
    p = arc_path(10.0)
    point = r * np.array([math.cos(phi), math.sin(phi)])
    q = p.query(point)
    assert q.lateral_error == pytest.approx(10.0 - r, abs=1e-5)  # inside of a left turn = left = positive
    # the polyline's closest point leaves the radial line by up to |r - R| * (half the turn per point)
    dtheta = (math.pi / 2) / (p.n - 1)
    tol = abs(r - 10.0) * dtheta / 2 + 1e-5
    np.testing.assert_allclose(q.foot, 10.0 * np.array([math.cos(phi), math.sin(phi)]), atol=tol)
    assert q.s == pytest.approx(10.0 * phi, abs=tol)
    assert q.heading == pytest.approx(phi + math.pi / 2, abs=dtheta)
    assert np.linalg.norm(point - q.foot) == pytest.approx(polyline_distance(p, point[None])[0], abs=1e-12)


def test_curvature_of_arc():
    p = arc_path(10.0)
    np.testing.assert_allclose(p.curvature, 0.1, atol=1e-9)


def test_batch_query_equals_single_queries():
    p = arc_path(10.0, n=401)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2.0, 14.0, size=(64, 2))
    q = p.query(pts)
    for i, pt in enumerate(pts):
        one = p.query(pt)
        assert one.segment == q.segment[i]
        np.testing.assert_allclose(one.foot, q.foot[i], atol=0)
        for f in ("s", "lateral_error", "heading", "speed"):
            assert getattr(one, f) == getattr(q, f)[i], f
    np.testing.assert_array_equal(p.lateral_error(pts), q.lateral_error)
    np.testing.assert_array_equal(p.heading_error(pts, np.zeros(64)), wrap_angle(-q.heading))


def test_heading_from_points():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(heading_from_points(xy), [0.0, math.pi / 2, math.pi, math.pi])


def test_resample_keeps_the_geometry():
    p = arc_path(10.0, n=101)
    r = p.resample(37)
    assert r.n == 37 and r.id == p.id
    assert r.length == pytest.approx(p.length, rel=1e-4)
    np.testing.assert_allclose(r.seg_len, r.seg_len.mean(), rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(r.xy, axis=1), 10.0, atol=1e-2)
    np.testing.assert_allclose(r.xy[[0, -1]], p.xy[[0, -1]], atol=1e-12)
    with pytest.raises(ValueError):
        p.resample(1)


# ------------------------------------------------------------------------------- stacked paths


def test_stacked_paths_query_by_path_index():
    a = straight_path()
    b = arc_path(10.0, n=101)
    arrays = stack_paths([a, b])
    assert arrays.xy.shape == (2, 101, 2)
    assert arrays.n_points.tolist() == [21, 101]
    # the short path is padded by extending its last segment straight on
    np.testing.assert_allclose(arrays.xy[0, 21:, 1], 0.0)
    assert (np.diff(arrays.xy[0, :, 0]) > 0).all()
    pts = np.array([[5.0, 2.0], [10.0 * math.cos(0.5) * 0.9, 10.0 * math.sin(0.5) * 0.9]])
    seg = np.array([a.nearest_segment(pts[:1])[0], b.nearest_segment(pts[1:])[0]])
    q = project(pts, seg, arrays, path_index=np.array([0, 1]))
    np.testing.assert_allclose(q.lateral_error, [2.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(q.s, [5.0, 5.0], atol=1e-3 + 1.0 * (math.pi / 2 / 100))
    # the same positions through the single-path API
    assert a.query(pts[0]).lateral_error == pytest.approx(q.lateral_error[0], abs=1e-12)
    assert b.query(pts[1]).lateral_error == pytest.approx(q.lateral_error[1], abs=1e-12)


# -------------------------------------------------------------------------------- properties

path_params = st.fixed_dictionaries(
    {
        "heading0": st.floats(-math.pi, math.pi),
        "amps": st.lists(st.floats(-0.04, 0.04), min_size=1, max_size=3),
        "freqs": st.lists(st.floats(0.02, 0.3), min_size=3, max_size=3),
        "phases": st.lists(st.floats(0.0, 2 * math.pi), min_size=3, max_size=3),
        "spacing": st.floats(0.1, 1.0),
        "length": st.floats(15.0, 60.0),
        "x0": st.floats(-100.0, 100.0),
        "y0": st.floats(-100.0, 100.0),
    }
)
offsets = st.lists(st.tuples(st.floats(-0.1, 1.1), st.floats(-3.0, 3.0)), min_size=1, max_size=24)
PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def points_near(path: Path, rel):
    """Points at fractions of the arc length (beyond the ends too), displaced sideways by an offset."""
    rel = np.asarray(rel, dtype=float)
    s = rel[:, 0] * path.length
    xy, heading, _ = path.at_arc_length(s)
    extra = s - np.clip(s, 0.0, path.length)  # along-track distance beyond the ends
    t = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    n = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return xy + extra[:, None] * t + rel[:, 1:2] * n


@PROPERTY
@given(params=path_params, rel=offsets)
def test_projection_properties(params, rel):
    p = smooth_path(**params)
    pts = points_near(p, rel)
    q = p.query(pts)
    vertex_dist = np.linalg.norm(pts[:, None, :] - p.xy[None], axis=-1).min(axis=1)
    # the lateral error is no larger than the distance to any vertex of the path
    assert (np.abs(q.lateral_error) <= vertex_dist + 1e-9).all()
    # the foot lies on the path, on the reported segment, at the reported arc length
    np.testing.assert_allclose(distance_to_segment(p, q.segment, q.foot), 0.0, atol=1e-9)
    foot_at_s, heading_at_s, speed_at_s = p.at_arc_length(q.s)
    np.testing.assert_allclose(foot_at_s, q.foot, atol=1e-7)
    np.testing.assert_allclose(wrap_angle(heading_at_s - q.heading), 0.0, atol=1e-9)
    np.testing.assert_allclose(speed_at_s, q.speed, atol=1e-9)
    assert ((q.s >= 0.0) & (q.s <= p.length + 1e-9)).all()
    # the foot is the closest point of the whole polyline
    np.testing.assert_allclose(np.linalg.norm(pts - q.foot, axis=1), polyline_distance(p, pts), atol=1e-9)
    # points that project inside the path: |lateral error| is that distance
    rel = np.asarray(rel, dtype=float)
    inside = (rel[:, 0] > 0.02) & (rel[:, 0] < 0.98)
    np.testing.assert_allclose(np.abs(q.lateral_error[inside]), np.abs(rel[inside, 1]), atol=0.05)
    np.testing.assert_array_equal(
        np.sign(q.lateral_error[inside & (np.abs(rel[:, 1]) > 0.1)]),
        np.sign(rel[inside & (np.abs(rel[:, 1]) > 0.1), 1]),
    )


@PROPERTY
@given(params=path_params, rel=offsets, shift=st.integers(-2, 2), window=st.integers(3, 8))
def test_nearest_in_window_matches_nearest_segment(params, rel, shift, window):
    p = smooth_path(**params)
    pts = points_near(p, rel)
    full = p.nearest_segment(pts)
    previous = np.clip(full + shift, 0, p.n - 2)
    local = nearest_in_window(pts, previous, p.arrays, window)
    same = local == full
    # where they differ it is a tie at the vertex the two neighbouring segments share
    assert (np.abs(local - full)[~same] == 1).all()
    np.testing.assert_allclose(
        distance_to_segment(p, local, pts)[~same], distance_to_segment(p, full, pts)[~same], atol=1e-9
    )
    q_local = project(pts, local, p.arrays)
    q_full = project(pts, full, p.arrays)
    np.testing.assert_allclose(q_local.foot, q_full.foot, atol=1e-9)
    np.testing.assert_allclose(q_local.s, q_full.s, atol=1e-9)


def test_nearest_in_window_tracks_a_moving_position():
    p = arc_path(10.0, n=801)
    phi = np.linspace(0.01, 1.55, 200)
    previous = np.array([0])
    for f in phi:
        pt = np.array([[9.5 * math.cos(f), 9.5 * math.sin(f)]])
        previous = nearest_in_window(pt, previous, p.arrays, window=5)
        assert previous[0] == p.nearest_segment(pt)[0]


# ----------------------------------------------------------------------------------------- torch


def _torch_arrays(path):
    return path.arrays.to(lambda a: torch.as_tensor(a))


def test_torch_and_numpy_give_identical_results():
    p = smooth_path(0.3, [0.03, -0.02], [0.1, 0.25, 0.2], [0.0, 1.0, 2.0], 0.25, 50.0)
    rng = np.random.default_rng(0)
    pts = points_near(p, np.stack([rng.uniform(-0.05, 1.05, 200), rng.uniform(-3, 3, 200)], axis=1))
    seg = p.nearest_segment(pts)
    previous = np.clip(seg + rng.integers(-2, 3, size=seg.shape), 0, p.n - 2)
    arrays_t = _torch_arrays(p)
    pts_t = torch.as_tensor(pts)

    local_np = nearest_in_window(pts, previous, p.arrays, 4)
    local_t = nearest_in_window(pts_t, torch.as_tensor(previous), arrays_t, 4)
    assert isinstance(local_t, torch.Tensor)
    np.testing.assert_array_equal(local_t.numpy(), local_np)

    q_np = project(pts, local_np, p.arrays)
    q_t = project(pts_t, local_t, arrays_t)
    for f in ("foot", "s", "lateral_error", "heading", "speed"):
        value = getattr(q_t, f)
        assert isinstance(value, torch.Tensor), f
        assert value.dtype == torch.float64
        np.testing.assert_allclose(value.numpy(), getattr(q_np, f), rtol=0, atol=1e-12, err_msg=f)


def test_torch_float32_and_multi_path():
    a, b = straight_path(), arc_path(10.0, n=201)
    arrays = stack_paths([a, b])
    arrays_t = arrays.to(
        lambda x: torch.as_tensor(x, dtype=torch.float32) if x.dtype.kind == "f" else torch.as_tensor(x)
    )
    pts = np.array([[5.0, 2.0], [0.0, 9.0], [8.0, 5.0]])
    path_index = np.array([0, 1, 1])
    previous = np.array([9, 195, 68])
    seg_np = nearest_in_window(pts, previous, arrays, 6, path_index)
    seg_t = nearest_in_window(
        torch.as_tensor(pts, dtype=torch.float32), torch.as_tensor(previous), arrays_t, 6, torch.as_tensor(path_index)
    )
    np.testing.assert_array_equal(seg_t.numpy(), seg_np)
    q = project(torch.as_tensor(pts, dtype=torch.float32), seg_t, arrays_t, torch.as_tensor(path_index))
    np.testing.assert_allclose(q.lateral_error.numpy(), [2.0, 1.0, 10.0 - math.hypot(8.0, 5.0)], atol=1e-4)


def test_lateral_error_is_differentiable_in_torch():
    p = arc_path(10.0, n=401)
    arrays_t = _torch_arrays(p)
    pts = torch.tensor(
        [[9.0 * math.cos(0.3), 9.0 * math.sin(0.3)], [11.0 * math.cos(1.1), 11.0 * math.sin(1.1)], [3.0, 3.0]],
        dtype=torch.float64,
        requires_grad=True,
    )
    seg = torch.as_tensor(p.nearest_segment(pts.detach().numpy()))
    q = project(pts, seg, arrays_t)
    (grad,) = torch.autograd.grad(q.lateral_error.sum(), pts)
    assert torch.isfinite(grad).all()
    d = arrays_t.seg_dir[0, seg]
    left_normal = torch.stack([-d[:, 1], d[:, 0]], dim=1)
    torch.testing.assert_close(grad, left_normal, rtol=0, atol=1e-12)
    # on a left arc the left normal points at the centre
    radial_in = -pts.detach() / pts.detach().norm(dim=1, keepdim=True)
    torch.testing.assert_close(grad, radial_in, rtol=0, atol=1e-2)
    # arc length grows along the segment direction
    q2 = project(pts, seg, arrays_t)
    (grad_s,) = torch.autograd.grad(q2.s.sum(), pts)
    torch.testing.assert_close(grad_s, d, rtol=0, atol=1e-12)
