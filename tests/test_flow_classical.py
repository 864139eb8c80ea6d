"""Classical normal flow, the OpenCV peers and the PEE metric, against closed-form translations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import sinusoid_texture
from nfvo.flow.classical import classical_flow, classical_normal_flow, derivative_normal_flow
from nfvo.flow.opencv import optical_flow
from nfvo.flow.pee import PEE, projection_error
from nfvo.geometry.warp import evaluation_mask, gradient_direction, image_gradient, normal_flow_from_flow

H, W = 120, 160


def smooth_texture(shift=(0.0, 0.0), seed=0, h=H, w=W):
    """Low-frequency plane waves sampled at (u - du, v - dv): an exact sub-pixel translation."""
    return sinusoid_texture(shift, h, w, seed, waves=12, k_range=(0.02, 0.06)).astype(np.float32)


def interior(a, m=16):
    return a[m:-m, m:-m]


def pee_of(normal, shift, img):
    grad = image_gradient(img)
    flow = np.broadcast_to(np.array(shift, np.float32), (*img.shape, 2))
    err = interior(projection_error(normal, flow, grad))
    _, mag = gradient_direction(grad)
    return float(err[interior(mag) > 2.0].mean())


@pytest.mark.parametrize("shift", [(0.3, -0.2), (0.45, 0.35), (-0.25, 0.1)])
def test_classical_exact_on_subpixel_translation(shift):
    a, b = smooth_texture(), smooth_texture(shift)
    assert pee_of(classical_normal_flow(a, b), shift, a) < 0.01
    flow = interior(classical_flow(a, b))
    np.testing.assert_allclose(flow.reshape(-1, 2).mean(0), shift, atol=0.01)


def test_classical_coarse_to_fine_handles_several_pixels_where_one_step_fails():
    shift = (4.6, -3.2)
    a, b = smooth_texture(), smooth_texture(shift)
    coarse = pee_of(classical_normal_flow(a, b), shift, a)
    one_step = pee_of(derivative_normal_flow(a, b), shift, a)
    assert coarse < 0.05
    assert one_step > 10 * coarse


def test_derivative_normal_flow_is_first_order_accurate():
    a, b = smooth_texture(), smooth_texture((0.1, 0.05))
    assert pee_of(derivative_normal_flow(a, b), (0.1, 0.05), a) < 0.01


def test_classical_ignores_exposure_jump():
    shift = (1.3, 0.7)
    a, b = smooth_texture(), smooth_texture(shift)
    assert pee_of(classical_normal_flow(a, 1.08 * b + 14.0), shift, a) < 0.05


@pytest.mark.parametrize("method", ["dis-fast", "dis-medium", "farneback"])
def test_peers_recover_a_translation(method):
    shift = (2.0, -1.0)
    a, b = smooth_texture(), smooth_texture(shift)
    flow = interior(optical_flow(a, b, method), 24)
    np.testing.assert_allclose(np.median(flow.reshape(-1, 2), axis=0), shift, atol=0.1)


def test_unknown_peer_is_refused():
    with pytest.raises(ValueError):
        optical_flow(smooth_texture(), smooth_texture(), "raft")


def test_projection_error_closed_form():
    img = smooth_texture()
    grad = image_gradient(img)
    g, _ = gradient_direction(grad)
    flow = np.random.default_rng(1).normal(size=(H, W, 2)).astype(np.float32)
    # the ground truth's own normal flow scores zero; a zero estimate scores |u.g|
    np.testing.assert_allclose(projection_error(normal_flow_from_flow(flow, grad), flow, grad), 0, atol=1e-5)
    np.testing.assert_allclose(projection_error(np.zeros_like(flow), flow, grad), np.abs((flow * g).sum(-1)),
                               rtol=1e-6)


def test_pee_is_pixel_weighted_over_pairs():
    rng = np.random.default_rng(2)
    acc, errs = PEE(), []
    for k, size in enumerate([(40, 50), (80, 60)]):
        img = smooth_texture(seed=k, h=size[0], w=size[1])
        grad = image_gradient(img)
        flow = rng.normal(size=(*size, 2)).astype(np.float32)
        valid = rng.random(size) > 0.2
        acc.add(np.zeros_like(flow), flow, valid, grad)
        _, mag = gradient_direction(grad)
        errs.append(projection_error(np.zeros_like(flow), flow, grad)[evaluation_mask(valid, mag)])
    assert acc.mean == pytest.approx(np.concatenate(errs).mean(), rel=1e-6)
    assert acc.count == sum(len(e) for e in errs)


@settings(max_examples=10, deadline=None)
@given(du=st.floats(-0.45, 0.45), dv=st.floats(-0.45, 0.45))
def test_classical_normal_flow_is_along_the_gradient(du, dv):
    a, b = smooth_texture(), smooth_texture((du, dv))
    n = classical_normal_flow(a, b)
    g, _ = gradient_direction(image_gradient(a))
    cross = n[..., 0] * g[..., 1] - n[..., 1] * g[..., 0]
    assert np.abs(cross).max() < 1e-4
