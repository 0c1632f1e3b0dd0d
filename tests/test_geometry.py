"""Geometry: rotations, transforms, distortion, projection, z-buffer and see-through removal.

References are independent of ``labelgen.geometry``: hand-computed matrices, scipy's Rotation,
``np.linalg.inv``, ``cv2.projectPoints`` and per-point / per-pixel Python loops written here. The
compiled kernel behind :func:`lidar_depth_sparse` is checked against the numpy reference
:func:`lidar_depth_sparse_numpy` (identical pixels and float32 depths) and against those loops.
"""

from __future__ import annotations

import math
import sys
import threading
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from labelgen.geometry import (
    ProjectionParams,
    SparseDepth,
    distort_normalized,
    inv_T,
    lidar_depth_image,
    lidar_depth_sparse,
    lidar_depth_sparse_numpy,
    make_T,
    pixel_rays,
    project_points,
    project_world_points,
    quat_to_rot,
    remove_see_through,
    rot_to_quat,
    sparse_depth_from_pixels,
    transform_points,
    undistort_normalized,
    unproject_depth,
    zbuffer,
)

DIST = np.array([-0.28, 0.09, 0.0012, -0.0007, -0.015])


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-5, 5, 3))


# --------------------------------------------------------------------------------------------
# Rotations and rigid transforms


def test_quaternion_to_matrix_hand_computed_rotations() -> None:
    c = math.sqrt(0.5)
    # 90 deg about z: x -> y, y -> -x
    np.testing.assert_allclose(quat_to_rot([c, 0, 0, c]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    # 120 deg about (1,1,1): cyclic x -> y -> z -> x
    np.testing.assert_allclose(quat_to_rot([0.5, 0.5, 0.5, 0.5]), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    # 180 deg about x; and a non-unit quaternion is normalised first
    np.testing.assert_allclose(quat_to_rot([0, 3, 0, 0]), np.diag([1, -1, -1]), atol=1e-15)
    # nuScenes-style camera: (0.5,-0.5,0.5,-0.5) sends the optical axis z to ego x, image x to ego -y
    R = quat_to_rot([0.5, -0.5, 0.5, -0.5])
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-15)


def test_quaternion_matrix_agrees_with_scipy_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # include the trace <= 0 branches of rot_to_quat: rotations by ~180 deg about each axis
    q[:3] = [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    q[3:6] = [[1e-3, 1, 0.1, 0], [1e-3, 0.1, 1, 0.2], [1e-3, 0, 0.2, 1]]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for qi in q:
        R = quat_to_rot(qi)
        np.testing.assert_allclose(R, Rotation.from_quat(qi[[1, 2, 3, 0]]).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        back = rot_to_quat(R)
        assert back[0] >= 0
        np.testing.assert_allclose(back, qi if qi[0] >= 0 else -qi, atol=1e-12)


def test_inverse_transform_matches_linalg_inverse() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = _random_T(rng)
        np.testing.assert_allclose(inv_T(T), np.linalg.inv(T), atol=1e-12)
        np.testing.assert_allclose(inv_T(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(50, 3))
    homog = np.c_[p, np.ones(50)] @ T.T
    np.testing.assert_allclose(transform_points(T, p), homog[:, :3], atol=1e-12)
    np.testing.assert_allclose(transform_points(inv_T(T), transform_points(T, p)), p, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Distortion


def test_distort_then_undistort_round_trips_to_1e9() -> None:
    g = np.linspace(-0.55, 0.55, 41)
    x, y = np.meshgrid(g, g * 0.6)
    xd, yd = distort_normalized(x, y, DIST)
    assert np.abs(xd - x).max() > 0.01  # the model does something
    xu, yu = undistort_normalized(xd, yd, DIST)
    np.testing.assert_allclose(xu, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(yu, y, rtol=0, atol=1e-9)


def test_distorted_projection_agrees_with_cv2_project_points() -> None:
    rng = np.random.default_rng(2)
    K = np.array([[800.0, 0, 640.0], [0, 810.0, 360.0], [0, 0, 1]])
    z = rng.uniform(2, 60, 3000)
    P = np.stack([rng.uniform(-0.7, 0.7, 3000) * z, rng.uniform(-0.4, 0.4, 3000) * z, z], axis=1)
    u, v, zz, idx = project_points(P, K, 1280, 720, DIST)
    assert len(idx) > 2000
    ref, _ = cv2.projectPoints(P[idx], np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(u, ref[:, 0, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v, ref[:, 0, 1], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(zz, P[idx, 2])
    # points cv2 places inside the image are exactly the kept ones
    allref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, DIST)
    inside = (allref[:, 0, 0] >= 0) & (allref[:, 0, 0] < 1280) & (allref[:, 0, 1] >= 0) & (allref[:, 0, 1] < 720)
    np.testing.assert_array_equal(np.flatnonzero(inside & (P[:, 2] > 1)), idx)


def test_points_folded_back_by_the_distortion_polynomial_are_rejected() -> None:
    # k1 = -0.5: r_d = r (1 - 0.5 r^2) peaks at r = 0.82 and folds back; r = 1.2 maps to r_d = 0.34,
    # inside a 800x600 image (f = 1000), though the point is far outside the field of view.
    K = np.array([[1000.0, 0, 400], [0, 1000.0, 300], [0, 0, 1]])
    dist = np.array([-0.5, 0, 0, 0, 0])
    P = np.array([[1.2, 0.0, 1.0], [0.3, 0.0, 1.0]]) * 10
    xd, _ = distort_normalized(np.array([1.2]), np.array([0.0]), dist)
    assert 0 < K[0, 0] * xd[0] + K[0, 2] < 800  # folded into the image by the polynomial
    u, v, z, idx = project_points(P, K, 800, 600, dist)
    np.testing.assert_array_equal(idx, [1])


# --------------------------------------------------------------------------------------------
# Projection


def _brute_force_project(Pw, K, T_world_cam, W, H, dist=None, min_depth=1.0):
    """Per-point loop: world -> camera with R^T (p - t), optional OpenCV distortion, keep inside."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    out = []
    for i, p in enumerate(Pw):
        d = p - t
        X = R[0, 0] * d[0] + R[1, 0] * d[1] + R[2, 0] * d[2]
        Y = R[0, 1] * d[0] + R[1, 1] * d[1] + R[2, 1] * d[2]
        Z = R[0, 2] * d[0] + R[1, 2] * d[1] + R[2, 2] * d[2]
        if not Z > min_depth:
            continue
        x, y = X / Z, Y / Z
        if dist is not None:
            k1, k2, p1, p2, k3 = dist
            r2 = x * x + y * y
            rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            x, y = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = K[0, 0] * x + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        if 0 <= u < W and 0 <= v < H:
            out.append((i, u, v, Z))
    a = np.array(out)
    return a[:, 0].astype(int), a[:, 1], a[:, 2], a[:, 3]


@pytest.mark.parametrize("dist", [None, np.array([-0.05, 0.01, 0.0005, -0.0003, 0.0])], ids=["pinhole", "distorted"])
def test_world_projection_matches_brute_force_loop(dist) -> None:
    rng = np.random.default_rng(3)
    K = np.array([[700.0, 0, 320.5], [0, 690.0, 241.0], [0, 0, 1]])
    T_world_cam = _random_T(rng)
    Pw = transform_points(T_world_cam, rng.uniform([-40, -30, -5], [40, 30, 60], size=(4000, 3)))
    u, v, z, idx = project_world_points(Pw, K, T_world_cam, 640, 480, dist)
    bi, bu, bv, bz = _brute_force_project(Pw, K, T_world_cam, 640, 480, dist)
    assert len(bi) > 500
    np.testing.assert_array_equal(idx, bi)
    np.testing.assert_allclose(u, bu, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v, bv, rtol=0, atol=1e-9)
    np.testing.assert_allclose(z, bz, rtol=0, atol=1e-9)


def test_min_depth_and_image_bounds_are_half_open() -> None:
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    # u = 100 x / z + 50: x/z = -0.5 -> u = 0 (kept), 0.5 -> u = 100 = width (dropped)
    P = np.array([[-1.0, 0, 2], [1.0, 0, 2], [0, -0.8, 2], [0, 0.8, 2], [0, 0, 1.0], [0, 0, 1.0 + 1e-9]])
    u, v, z, idx = project_points(P, K, 100, 80, None, min_depth_m=1.0)
    np.testing.assert_array_equal(idx, [0, 2, 5])
    np.testing.assert_allclose(u[:2], [0.0, 50.0])
    np.testing.assert_allclose(v[:2], [40.0, 0.0])


@pytest.mark.parametrize("dist", [None, DIST], ids=["pinhole", "distorted"])
def test_unprojected_pixel_centres_reproject_into_their_own_pixel(dist) -> None:
    rng = np.random.default_rng(4)
    W, H = 96, 64
    K = np.array([[80.0, 0, 47.3], [0, 82.0, 31.9], [0, 0, 1]])
    depth = rng.uniform(1.5, 80, size=(H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.2] = 0
    pts = unproject_depth(depth, K, dist)
    assert np.all(pts[depth == 0] == 0)
    np.testing.assert_allclose(pts[..., 2], depth, rtol=0, atol=0)
    rows, cols = np.nonzero(depth)
    u, v, z, idx = project_points(pts[rows, cols], K, W, H, dist)
    assert len(idx) == len(rows)  # every valid pixel comes back
    np.testing.assert_array_equal(np.floor(u).astype(int), cols)
    np.testing.assert_array_equal(np.floor(v).astype(int), rows)
    np.testing.assert_allclose(u, cols + 0.5, atol=1e-7)
    np.testing.assert_allclose(v, rows + 0.5, atol=1e-7)
    np.testing.assert_allclose(z, depth[rows, cols], rtol=1e-12)
    # rays have z = 1
    assert np.all(pixel_rays(K, W, H, dist)[..., 2] == 1)


# --------------------------------------------------------------------------------------------
# Z-buffer


def test_zbuffer_nearest_wins_and_pixels_are_floor_assigned() -> None:
    u = np.array([3.0, 3.5, 3.999, 4.0, 4.5, 0.0, 5.999, 2.2, 2.7])
    v = np.array([1.2, 1.9, 1.999, 1.0, 1.5, 0.0, 3.999, 1.999, 2.0])
    z = np.array([5.0, 2.0, 1.5, 2.5, 3.0, 7.0, 4.0, 6.0, 8.0])
    # (3,1): 5, 2, 1.5 -> 1.5.  (4,1): u = 4.0 belongs to column 4, 2.5 beats 3.0.
    # (2,1) gets v = 1.999; (2,2) gets v = 2.0.  Corners (0,0) and (5,3).
    expected = np.zeros((4, 6), np.float32)
    expected[1, 3], expected[1, 4], expected[0, 0], expected[3, 5] = 1.5, 2.5, 7.0, 4.0
    expected[1, 2], expected[2, 2] = 6.0, 8.0
    rng = np.random.default_rng(5)
    for _ in range(5):  # the result does not depend on the order of the points
        p = rng.permutation(len(u))
        depth = zbuffer(u[p], v[p], z[p], 6, 4)
        assert depth.dtype == np.float32 and depth.shape == (4, 6)
        np.testing.assert_array_equal(depth, expected)


def test_zbuffer_matches_per_pixel_minimum_loop() -> None:
    rng = np.random.default_rng(6)
    W, H, n = 40, 30, 5000
    u, v = rng.uniform(0, W, n), rng.uniform(0, H, n)
    z = rng.uniform(1, 100, n)
    ref = np.zeros((H, W), np.float32)
    for ui, vi, zi in zip(u, v, z):
        c, r = int(math.floor(ui)), int(math.floor(vi))
        if ref[r, c] == 0 or zi < ref[r, c]:
            ref[r, c] = zi
    np.testing.assert_array_equal(zbuffer(u, v, z, W, H), ref)


# --------------------------------------------------------------------------------------------
# See-through removal


def _brute_force_see_through(depth, window, rel, abs_m):
    H, W = depth.shape
    h = window // 2
    out = depth.copy()
    for r in range(H):
        for c in range(W):
            d = depth[r, c]
            if d <= 0:
                continue
            win = depth[max(0, r - h) : r + h + 1, max(0, c - h) : c + h + 1]
            m = win[win > 0].min()
            if d - m > max(np.float32(abs_m), np.float32(rel) * m):
                out[r, c] = 0
    return out


def test_see_through_drops_far_points_in_gaps_of_a_near_object() -> None:
    H, W = 30, 40
    depth = np.zeros((H, W), np.float32)
    depth[10:15, 10:21:2] = 8.0  # near object (e.g. a fence) with one-pixel gaps
    depth[10:15, 11:20:2] = 30.0  # far wall visible through the gaps
    depth[10, 23] = 30.0  # 3 px right of the object's last column (20): inside a 7x7 window
    depth[10, 24] = 30.0  # 4 px away: outside
    depth[25, 35] = 30.0  # isolated far point
    out = remove_see_through(depth, window_px=7, rel=0.1, abs_m=0.5)
    expected = depth.copy()
    expected[10:15, 11:20:2] = 0
    expected[10, 23] = 0
    np.testing.assert_array_equal(out, expected)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(depth[10:15, 11:20:2], 30.0)  # input not modified
    # window 1 (or 0) disables the rule
    np.testing.assert_array_equal(remove_see_through(depth, window_px=1), depth)


@pytest.mark.parametrize(
    "near, far, rel, abs_m, dropped",
    [
        (8.0, 9.0, 0.125, 0.5, False),  # d - m = 1.0 = rel * m: not more than the margin -> kept
        (8.0, 9.0078125, 0.125, 0.5, True),  # just above rel * m
        (2.0, 2.5, 0.125, 0.5, False),  # rel * m = 0.25 < abs: margin 0.5, exactly at it -> kept
        (2.0, 2.5078125, 0.125, 0.5, True),
        (2.0, 2.3, 0.125, 0.25, True),  # a smaller abs margin now lets rel (0.25) decide
    ],
)
def test_see_through_threshold_boundary(near, far, rel, abs_m, dropped) -> None:
    depth = np.zeros((9, 9), np.float32)
    depth[4, 4] = near
    depth[4, 5] = far
    out = remove_see_through(depth, window_px=3, rel=rel, abs_m=abs_m)
    assert out[4, 4] == near
    assert out[4, 5] == (0 if dropped else far)


@pytest.mark.parametrize("window, dropped", [(3, [1]), (5, [1, 2]), (7, [1, 2, 3])])
def test_see_through_window_size_is_the_full_side(window, dropped) -> None:
    depth = np.zeros((12, 12), np.float32)
    depth[2, 2] = 5.0
    for k in range(1, 5):  # far points at Chebyshev distance k (diagonal)
        depth[2 + k, 2 + k] = 50.0 + k
    out = remove_see_through(depth, window_px=window)
    gone = [k for k in range(1, 5) if out[2 + k, 2 + k] == 0]
    assert gone == dropped


def test_see_through_matches_brute_force_at_image_borders_and_in_clutter() -> None:
    rng = np.random.default_rng(7)
    H, W = 37, 53
    depth = np.where(rng.random((H, W)) < 0.25, rng.uniform(1, 60, (H, W)), 0).astype(np.float32)
    for window, rel, abs_m in [(7, 0.1, 0.5), (5, 0.3, 2.0), (3, 0.0, 0.0)]:
        np.testing.assert_array_equal(
            remove_see_through(depth, window, rel, abs_m), _brute_force_see_through(depth, window, rel, abs_m)
        )


def test_lidar_depth_image_is_projection_zbuffer_then_see_through() -> None:
    rng = np.random.default_rng(8)
    W, H = 64, 48
    K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])
    T_world_cam = _random_T(rng)
    cam = np.concatenate([rng.uniform([-20, -15, 2], [20, 15, 25], (3000, 3)), rng.uniform(-30, 30, (500, 3))])
    Pw = transform_points(T_world_cam, cam)
    params = ProjectionParams(min_depth_m=1.0, see_through_window_px=5, see_through_rel=0.2, see_through_abs_m=1.0)
    got = lidar_depth_image(Pw, K, T_world_cam, W, H, None, params)
    _, bu, bv, bz = _brute_force_project(Pw, K, T_world_cam, W, H)
    zb = np.zeros((H, W), np.float32)
    for ui, vi, zi in zip(bu, bv, bz):
        c, r = int(math.floor(ui)), int(math.floor(vi))
        if zb[r, c] == 0 or np.float32(zi) < zb[r, c]:
            zb[r, c] = zi
    ref = _brute_force_see_through(zb, 5, 0.2, 1.0)
    assert (ref > 0).sum() > 150 and (ref != zb).sum() > 50
    np.testing.assert_array_equal(got, ref)


def test_zbuffer_rejects_pixels_outside_the_image_and_non_positive_depth() -> None:
    with pytest.raises(ValueError, match="outside the 6x4 image"):
        zbuffer(np.array([6.0]), np.array([1.0]), np.array([2.0]), 6, 4)
    with pytest.raises(ValueError, match="outside"):
        zbuffer(np.array([-0.001]), np.array([1.0]), np.array([2.0]), 6, 4)
    with pytest.raises(ValueError, match="depths must be > 0"):
        zbuffer(np.array([1.0]), np.array([1.0]), np.array([0.0]), 6, 4)
    assert not zbuffer(np.array([]), np.array([]), np.array([]), 6, 4).any()


# --------------------------------------------------------------------------------------------
# Compiled kernel (labelgen._kernels) vs the numpy reference

NUSCENES = Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"


def _random_problem(rng: np.random.Generator, distorted: bool, skew: bool):
    """A random camera and a cloud that exercises every branch: points behind the camera, outside
    the image, on its borders, several per pixel, near objects in front of far walls (see-through),
    and points exactly on pixel borders (integer u or v)."""
    W, H = int(rng.integers(20, 130)), int(rng.integers(15, 100))
    f = rng.uniform(0.4, 1.5) * W
    K = np.array([[f, rng.uniform(-3, 3) if skew else 0.0, W * rng.uniform(0.3, 0.7)], [0, f * rng.uniform(0.9, 1.1), H * rng.uniform(0.3, 0.7)], [0, 0, 1]])  # fmt: skip
    dist = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1), *rng.uniform(-2e-3, 2e-3, 2), rng.uniform(-0.02, 0.02)]) if distorted else None  # fmt: skip
    T_world_cam = _random_T(rng)
    n = int(rng.integers(200, 4000))
    z = np.concatenate([rng.uniform(-5, 3, n // 10), rng.uniform(0.5, 80, n)])
    z[: n // 20] = rng.choice([1.0, 1.0 + 1e-12, 2.0], n // 20)  # at and just past min_depth
    half_w, half_h = 1.3 * W / f / 2, 1.3 * H / f / 2
    xn, yn = rng.uniform(-half_w, half_w, len(z)), rng.uniform(-half_h, half_h, len(z))
    cam = np.stack([xn * z, yn * z, z], axis=1)
    near = rng.random(len(z)) < 0.3  # a near layer in front of the far points, with gaps
    cam[near] *= rng.uniform(0.05, 0.3, (near.sum(), 1))
    # exact pixel borders: identity-K-like points with integer u (pinhole only: distortion moves them)
    k = len(z) // 10
    cam[:k, 0] = (rng.integers(0, W + 1, k) - K[0, 2]) / K[0, 0] * cam[:k, 2]
    pts = np.concatenate([cam, cam[rng.integers(0, len(cam), n // 4)] * 1.0000001])  # duplicates per pixel
    return transform_points(T_world_cam, pts), K, T_world_cam, W, H, dist


@pytest.mark.parametrize(
    "distorted, skew", [(False, False), (False, True), (True, False), (True, True)], ids=["pinhole", "skew", "distorted", "distorted-skew"]
)  # fmt: skip
def test_kernel_matches_numpy_reference_on_random_problems(distorted, skew) -> None:
    rng = np.random.default_rng(100 + 2 * distorted + skew)
    n_dropped = n_px = 0
    for trial in range(60):
        Pw, K, T_world_cam, W, H, dist = _random_problem(rng, distorted, skew)
        window = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12][trial % 11]
        params = ProjectionParams(
            min_depth_m=float(rng.choice([1.0, 0.5, 3.0])),
            see_through_window_px=window,
            see_through_rel=float(rng.choice([0.0, 0.1, 0.25])),
            see_through_abs_m=float(rng.choice([0.0, 0.5, 2.0])),
        )
        got = lidar_depth_sparse(Pw, K, T_world_cam, W, H, dist, params)
        ref = lidar_depth_sparse_numpy(Pw, K, T_world_cam, W, H, dist, params)
        assert got.lin.dtype == np.int64 and got.depth.dtype == np.float32
        np.testing.assert_array_equal(got.lin, ref.lin, err_msg=f"trial {trial}")
        np.testing.assert_array_equal(got.depth, ref.depth, err_msg=f"trial {trial}")
        n_px += len(got.lin)
        if window > 1:
            n_dropped += len(lidar_depth_sparse(Pw, K, T_world_cam, W, H, dist, ProjectionParams(params.min_depth_m, 0)).lin) - len(got.lin)  # fmt: skip
    assert n_px > 20_000 and n_dropped > 1_000  # the problems exercise the z-buffer and the see-through rule


def test_kernel_matches_brute_force_loops_at_image_borders() -> None:
    # Windows clipped at all four borders and corners: a near point in each corner and far points
    # around it, projected by the kernel, against the per-pixel brute force (independent of both paths).
    W, H = 30, 20
    K = np.array([[20.0, 0, 15.0], [0, 20.0, 10.0], [0, 0, 1]])
    rng = np.random.default_rng(9)
    cols, rows = rng.integers(0, W, 400), rng.integers(0, H, 400)
    cols[:4], rows[:4] = [0, W - 1, 0, W - 1], [0, 0, H - 1, H - 1]
    z = np.where(np.arange(400) < 4, 3.0, rng.uniform(5, 40, 400))
    u, v = cols + rng.uniform(0.01, 0.99, 400), rows + rng.uniform(0.01, 0.99, 400)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    for window in (3, 4, 7, 10):
        params = ProjectionParams(1.0, window, 0.1, 0.5)
        got = lidar_depth_sparse(cam, K, np.eye(4), W, H, None, params).to_dense()
        zb = np.zeros((H, W), np.float32)
        for c, r, zi in zip(cols, rows, z):
            if zb[r, c] == 0 or np.float32(zi) < zb[r, c]:
                zb[r, c] = zi
        if window % 2:
            np.testing.assert_array_equal(got, _brute_force_see_through(zb, window, 0.1, 0.5))
        else:  # even windows: cv2's anchor puts the extra row/column below/right of the pixel
            np.testing.assert_array_equal(got, remove_see_through(zb, window, 0.1, 0.5))
        assert (got[[0, 0, -1, -1], [0, -1, 0, -1]] == 3.0).all()


def test_kernel_matches_numpy_reference_on_real_nuscenes_sample() -> None:
    if not (NUSCENES / "v1.0-mini").is_dir():
        pytest.skip(f"real nuScenes sample not found at {NUSCENES.resolve()} (see ../shared/data/real/README.md)")
    from labelgen.adapters.nuscenes import NuScenesAdapter

    adapter = NuScenesAdapter(NUSCENES.resolve())
    frame = next(adapter.frames(adapter.scenes()[0].id))
    points = frame.load_points()
    total = 0
    for cam in frame.cameras:
        args = (points, cam.K, cam.T_world_cam, cam.width, cam.height)
        got, ref = lidar_depth_sparse(*args), lidar_depth_sparse_numpy(*args)
        np.testing.assert_array_equal(got.lin, ref.lin, err_msg=cam.name)
        np.testing.assert_array_equal(got.depth, ref.depth, err_msg=cam.name)
        # The BLAS projection (project_world_points) rounds differently (~1e-13 px), which may move
        # a point across a pixel border; on this sample it moves none.
        u, v, z, _ = project_world_points(*args)
        blas = sparse_depth_from_pixels(u, v, z, cam.width, cam.height)
        assert len(np.setxor1d(blas.lin, got.lin)) <= 2, cam.name
        total += len(got.lin)
    assert total > 20_000  # six 1600x900 cameras, ~3.7k pixels each


def test_kernel_is_thread_safe() -> None:
    rng = np.random.default_rng(11)
    problems = [_random_problem(rng, bool(i % 2), False) for i in range(8)]
    expected = [lidar_depth_sparse(*p) for p in problems]
    results: dict[int, list] = {}

    def work(t: int) -> None:
        results[t] = [lidar_depth_sparse(*problems[(t + k) % 8]) for k in range(16)]

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for t, res in results.items():
        for k, r in enumerate(res):
            e = expected[(t + k) % 8]
            np.testing.assert_array_equal(r.lin, e.lin)
            np.testing.assert_array_equal(r.depth, e.depth)


def test_kernel_edge_cases_empty_and_depth_that_rounds_to_zero() -> None:
    K = np.array([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])
    for pts in (np.zeros((0, 3)), np.array([[0.0, 0, -5], [0, 0, 0.5], [100.0, 0, 2]])):  # none kept
        got = lidar_depth_sparse(pts, K, np.eye(4), 40, 30)
        assert len(got.lin) == 0 and got.lin.dtype == np.int64 and got.depth.dtype == np.float32
        assert not got.to_dense().any()
    tiny = np.array([[0.0, 0.0, 1e-50]])  # kept by min_depth 0, but float32(z) == 0 would mean "no value"
    params = ProjectionParams(min_depth_m=0.0)
    for fn in (lidar_depth_sparse, lidar_depth_sparse_numpy):
        with pytest.raises(ValueError, match="depths must be > 0"):
            fn(tiny, K, np.eye(4), 40, 30, None, params)


def test_without_numba_the_numpy_path_runs_with_a_warning(monkeypatch) -> None:
    import labelgen.geometry as geometry

    rng = np.random.default_rng(12)
    Pw, K, T_world_cam, W, H, dist = _random_problem(rng, False, False)
    expected = lidar_depth_sparse(Pw, K, T_world_cam, W, H, dist)
    monkeypatch.setitem(sys.modules, "labelgen._kernels", None)  # makes the import raise ImportError
    monkeypatch.setattr(geometry, "_NO_KERNEL_WARNED", False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = lidar_depth_sparse(Pw, K, T_world_cam, W, H, dist)
    assert any("pip install 'numba" in str(w.message) for w in caught)
    np.testing.assert_array_equal(got.lin, expected.lin)
    np.testing.assert_array_equal(got.depth, expected.depth)


def test_sparse_depth_from_dense_gather_and_to_dense_round_trip() -> None:
    rng = np.random.default_rng(13)
    H, W = 17, 29
    dense = np.where(rng.random((H, W)) < 0.1, rng.uniform(1, 80, (H, W)), 0.0).astype(np.float32)
    dense[3, 4] = np.nan  # not a LiDAR pixel (0 and NaN mean "none")
    sparse = SparseDepth.from_dense(dense)
    sel = dense > 0
    assert sparse.shape == (H, W) and len(sparse) == int(sel.sum())
    np.testing.assert_array_equal(sparse.lin, np.flatnonzero(sel))  # sorted, row-major
    np.testing.assert_array_equal(sparse.depth, dense[sel])
    np.testing.assert_array_equal(sparse.to_dense(), np.where(sel, dense, 0))
    rows, cols = np.nonzero(sel)
    np.testing.assert_array_equal(sparse.rows, rows)
    np.testing.assert_array_equal(sparse.cols, cols)
    # gather reads another image at the LiDAR pixels in the order of a dense boolean selector
    other = rng.standard_normal((H, W)).astype(np.float32)
    np.testing.assert_array_equal(sparse.gather(other), other[sel])
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(sparse.gather(rgb), rgb[sel])
    with pytest.raises(ValueError, match="expected"):
        sparse.gather(other[:-1])
    with pytest.raises(ValueError, match="expected an"):
        SparseDepth.from_dense(dense[None])


def test_lidar_depth_image_is_the_dense_form_of_lidar_depth_sparse() -> None:
    rng = np.random.default_rng(14)
    for i in range(4):
        problem = _random_problem(rng, bool(i % 2), bool(i // 2))
        sparse = lidar_depth_sparse(*problem)
        dense = lidar_depth_image(*problem)
        np.testing.assert_array_equal(sparse.to_dense(), dense)
        back = SparseDepth.from_dense(dense)
        np.testing.assert_array_equal(back.lin, sparse.lin)
        np.testing.assert_array_equal(back.depth, sparse.depth)


def test_dense_scratch_equals_to_dense_and_leaves_the_buffer_clean() -> None:
    rng = np.random.default_rng(15)
    H, W = 23, 31
    images = [np.where(rng.random((H, W)) < 0.2, rng.uniform(1, 50, (H, W)), 0).astype(np.float32) for _ in range(3)]
    for dense in images:
        sparse = SparseDepth.from_dense(dense)
        with sparse.dense_scratch() as view:
            np.testing.assert_array_equal(view, dense)
            assert view.shape == (H, W) and view.dtype == np.float32
            with sparse.dense_scratch() as nested:  # nested on one thread: a fresh image, same values
                assert nested is not view and not np.shares_memory(nested, view)
                np.testing.assert_array_equal(nested, dense)
        assert not view.any()  # zeroed again on exit (the next image starts clean)
    with pytest.raises(RuntimeError), SparseDepth.from_dense(images[0]).dense_scratch() as view:
        raise RuntimeError("consumer failed")
    assert not view.any()
    # threads get their own buffers
    results: dict[int, bool] = {}

    def work(t: int) -> None:
        ok = True
        for k in range(50):
            dense = images[(t + k) % 3]
            with SparseDepth.from_dense(dense).dense_scratch() as view:
                ok &= bool(np.array_equal(view, dense))
        results[t] = ok

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert results == {0: True, 1: True, 2: True, 3: True}
