"""Geometry ground floor: conventions against closed forms and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from nfvo.geometry import (
    A_matrix,
    B_matrix,
    Camera,
    camera_to_ned,
    discrete_from_velocity,
    inverse,
    matrix_to_tq,
    motion_field,
    ned_to_camera,
    relative_poses,
    rotation_angle,
    rotational_normal_flow,
    tq_to_matrix,
    velocity_from_discrete,
)
from nfvo.geometry.warp import flow_from_depth, normal_flow_from_flow

seeds = st.integers(0, 2**32 - 1)


def random_poses(rng, n=5, scale=3.0):
    t = rng.normal(scale=scale, size=(n, 3))
    q = Rotation.random(n, random_state=rng).as_quat()
    return tq_to_matrix(t, q)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_tq_round_trip(seed):
    T = random_poses(np.random.default_rng(seed))
    t, q = matrix_to_tq(T)
    np.testing.assert_allclose(tq_to_matrix(t, q), T, atol=1e-12)
    assert (q[:, 3] >= 0).all()


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_inverse_and_ned_round_trip(seed):
    T = random_poses(np.random.default_rng(seed))
    np.testing.assert_allclose(inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(camera_to_ned(ned_to_camera(T)), T, atol=1e-12)
    # Relative motion is a property of the trajectory, independent of the world frame's axes.
    rel_cam = relative_poses(ned_to_camera(T))
    rel_ned = relative_poses(T)
    np.testing.assert_allclose(rotation_angle(rel_cam[:, :3, :3]), rotation_angle(rel_ned[:, :3, :3]), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(rel_cam[:, :3, 3], axis=1), np.linalg.norm(rel_ned[:, :3, 3], axis=1))


def test_ned_axes():
    # A NED camera that moved 1 m forward (x), and one that yawed right by 90 deg about NED z (down).
    fwd = np.eye(4)
    fwd[0, 3] = 1.0
    np.testing.assert_allclose(ned_to_camera(fwd)[:3, 3], [0, 0, 1])
    yaw = np.eye(4)
    yaw[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    # In camera axes that is a rotation about +y (down): the forward axis z turns towards +x (right).
    R = ned_to_camera(yaw)[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_camera_resize_maps_pixel_centres():
    cam = Camera(320.0, 320.0, 320.0, 240.0, 640, 480)
    half = cam.resized(320, 240)
    # The point at calibrated (0, 0) is the same scene direction at both resolutions.
    np.testing.assert_allclose(half.to_calibrated(np.array([half.cx, half.cy])), [0, 0])
    # The top-left corner of the image (-0.5, -0.5) stays the corner.
    corner = cam.to_calibrated(np.array([-0.5, -0.5]))
    np.testing.assert_allclose(half.to_calibrated(np.array([-0.5, -0.5])), corner)
    assert half.fx == 160.0 and half.cx == 159.75
    uv = np.random.default_rng(0).uniform(0, 600, size=(10, 2))
    np.testing.assert_allclose(cam.to_pixels(cam.to_calibrated(uv)), uv)


def test_camera_from_fov_and_validation():
    cam = Camera.from_fov(90.0, 640, 480)
    assert cam.fx == pytest.approx(320.0)
    with pytest.raises(ValueError):
        Camera(0.0, 1.0, 0, 0, 10, 10)


@given(seeds)
@settings(max_examples=20, deadline=None)
def test_velocity_discrete_round_trip(seed):
    rng = np.random.default_rng(seed)
    V, W = rng.normal(size=(4, 3)), rng.normal(scale=0.3, size=(4, 3))
    V2, W2 = velocity_from_discrete(discrete_from_velocity(V, W))
    np.testing.assert_allclose(V2, V, atol=1e-12)
    np.testing.assert_allclose(W2, W, atol=1e-12)


def test_motion_field_is_the_limit_of_discrete_projection():
    """u = (1/Z) A V + B Omega equals d/dt of the projection of a static point seen by the moving camera."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.8, 0.8, size=(200, 2))
    Z = rng.uniform(1.0, 20.0, size=200)
    V, W = np.array([0.3, -0.2, 1.0]), np.array([0.02, -0.05, 0.01])
    X = np.column_stack([xy * Z[:, None], Z])
    eps = 1e-6
    T_rel = discrete_from_velocity(eps * V, eps * W)[0]
    X1 = (X - T_rel[:3, 3]) @ T_rel[:3, :3]
    fd = (X1[:, :2] / X1[:, 2:] - xy) / eps
    np.testing.assert_allclose(motion_field(xy, 1.0 / Z, V, W), fd, rtol=1e-4, atol=1e-6)


def test_rotational_normal_flow_is_the_projection_of_the_rotated_ray():
    """Independent of the module: the rotated ray through scipy's rotation, projected; the first-order model
    agrees only for small angles."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.6, 0.6, size=(300, 2))
    g = rng.normal(size=(300, 2))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    for w in (np.array([1e-5, -2e-5, 1e-5]), np.array([0.05, -0.1, 0.04])):
        R = Rotation.from_rotvec(w).as_matrix()
        ray = R.T @ np.column_stack([xy, np.ones(300)]).T
        exact = (g * (ray[:2] / ray[2]).T).sum(1) - (g * xy).sum(1)
        np.testing.assert_allclose(rotational_normal_flow(g, xy, R), exact, atol=1e-12)
        first_order = (g * (B_matrix(xy) @ w)).sum(1)
        gap = np.abs(first_order - exact).max() / np.abs(exact).max()
        assert gap < 1e-4 if np.abs(w).max() < 1e-3 else gap > 0.05  # 6.6 deg: the first order is off


def test_motion_matrices_torch_matches_numpy():
    torch = pytest.importorskip("torch")
    xy = np.random.default_rng(1).normal(size=(7, 2))
    np.testing.assert_allclose(A_matrix(torch.from_numpy(xy)).numpy(), A_matrix(xy))
    np.testing.assert_allclose(B_matrix(torch.from_numpy(xy)).numpy(), B_matrix(xy))


def test_flow_from_depth_closed_form_translation():
    cam = Camera(100.0, 100.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 5.0)
    T_rel = np.eye(4)
    T_rel[0, 3] = 0.1  # camera moves 0.1 m right: the scene moves left by fx * 0.1 / 5 = 2 px
    flow, valid = flow_from_depth(depth, T_rel, cam, depth_next=depth)
    np.testing.assert_allclose(flow[valid][:, 0], -2.0, atol=1e-5)
    np.testing.assert_allclose(flow[valid][:, 1], 0.0, atol=1e-5)
    assert not valid[:, :2].any() and valid[:, 2:].all()  # the first two columns leave the image


def test_flow_from_depth_occlusion():
    cam = Camera(100.0, 100.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 5.0)
    nearer = depth.copy()
    nearer[:, 20:30] = 2.0  # something appeared in front in frame i+1
    _, valid = flow_from_depth(depth, np.eye(4), cam, depth_next=nearer)
    assert not valid[:, 20:30].any() and valid[:, :20].all()


def test_normal_flow_is_the_projection_on_the_gradient():
    rng = np.random.default_rng(5)
    flow = rng.normal(size=(8, 9, 2)).astype(np.float32)
    grad = rng.normal(size=(8, 9, 2)).astype(np.float32)
    n = normal_flow_from_flow(flow, grad)
    g = grad / np.linalg.norm(grad, axis=-1, keepdims=True)
    np.testing.assert_allclose((n * g).sum(-1), (flow * g).sum(-1), atol=1e-5)
    np.testing.assert_allclose(n[..., 0] * g[..., 1] - n[..., 1] * g[..., 0], 0.0, atol=1e-5)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_quaternions_and_angles_match_scipy(seed):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(20, random_state=rng)
    R = rot.as_matrix()
    np.testing.assert_allclose(tq_to_matrix(np.zeros((20, 3)), rot.as_quat())[:, :3, :3], R, atol=1e-12)
    q = matrix_to_tq(tq_to_matrix(np.zeros((20, 3)), rot.as_quat()))[1]
    ref = rot.as_quat()
    ref[ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(rotation_angle(R), rot.magnitude(), atol=1e-12)
    tiny = Rotation.from_rotvec(rng.normal(size=(5, 3)) * 1e-7)
    np.testing.assert_allclose(rotation_angle(tiny.as_matrix()), tiny.magnitude(), rtol=1e-8)


def test_so3_between_is_the_turn_in_the_first_frame():
    from scipy.spatial.transform import Rotation

    from nfvo.geometry.lie import so3_between

    rng = np.random.default_rng(4)
    A = Rotation.random(5, random_state=1).as_matrix()
    w = rng.normal(size=(5, 3)) * 0.3
    B = A @ Rotation.from_rotvec(w).as_matrix()
    np.testing.assert_allclose(so3_between(A, B), w, atol=1e-12)


def test_se3_adjoint_moves_a_twist_across_a_pose():
    """T exp(xi^) T^-1 = exp((Ad(T) xi)^) exactly, for twists xi = (v, w) (closed form through expm)."""
    from scipy.linalg import expm

    from nfvo.geometry.lie import se3_adjoint, so3_exp

    def twist(xi):
        v, w = xi[:3], xi[3:]
        X = np.zeros((4, 4))
        X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        X[:3, 3] = v
        return X

    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = so3_exp(rng.normal(size=3))[0], rng.normal(size=3)
    xi = rng.normal(size=6)
    np.testing.assert_allclose(T @ expm(twist(xi)) @ np.linalg.inv(T), expm(twist(se3_adjoint(T) @ xi)), atol=1e-10)
