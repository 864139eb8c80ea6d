"""NFlowNet: size, shapes and units at any input size, learning, checkpoints, the inference API."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import sinusoid_texture
from nfvo.errors import ModelError, NfvoError
from nfvo.flow.infer import NormalFlowEstimator
from nfvo.flow.nflownet import (
    NFlowNet,
    NFlowNetConfig,
    contrast_normalise,
    correlation,
    count_parameters,
    default_weights_path,
    load_nflownet,
    read_checkpoint,
    save_checkpoint,
)
from nfvo.flow.train import nflownet_loss
from nfvo.geometry.warp import gradient_direction, image_gradient

PAPER_PARAMETERS = 2_720_000


def texture(shift=(0.0, 0.0), h=64, w=80, seed=0):
    return sinusoid_texture(shift, h, w, seed).astype(np.float32)


@pytest.mark.parametrize("init", ["dis", "zero"])
def test_parameter_count_within_the_papers_budget(init):
    assert count_parameters(NFlowNet(NFlowNetConfig(init=init))) <= PAPER_PARAMETERS


@pytest.mark.parametrize("size", [(37, 51), (61, 97), (32, 32), (5, 7)])
def test_output_shape_and_pixel_units_at_odd_sizes(size):
    torch.manual_seed(0)
    model = NFlowNet().eval()
    a = torch.rand(2, 1, *size) * 255
    b = torch.rand(2, 1, *size) * 255
    init = torch.randn(2, 2, *size) * 5
    with torch.no_grad():
        flow, log_b = model(a, b, init)
        assert flow.shape == (2, 2, *size) and log_b.shape == (2, 1, *size)
        # a fresh network predicts no correction: the initial flow comes back in the same pixels
        torch.testing.assert_close(flow, init)
        # a correction is in pixels of the input: a bias of the last layer moves every pixel alike
        model.head[-1].bias.data[:2] = torch.tensor([0.25, -0.5])
        flow2, _ = model(a, b, init)
    torch.testing.assert_close(flow2 - init, torch.tensor([4.0, -8.0]).view(1, 2, 1, 1).expand_as(init))


def test_correlation_peaks_at_the_displacement():
    a = contrast_normalise(torch.from_numpy(texture(h=40, w=40))[None, None])
    b = torch.roll(a, shifts=(2, -1), dims=(2, 3))  # b(x + d) = a(x) for d = (-1, 2) in (u, v)
    vol = correlation(a, b, 3)[0, :, 10:30, 10:30].mean((1, 2))
    dy, dx = divmod(int(vol.argmax()), 7)
    assert (dx - 3, dy - 3) == (-1, 2)


def test_correlation_is_the_direct_mean():
    """The volume (formed row by row, box-filtered by shifted sums) is the 3x3 mean of a(x) b(x + d) with the
    borders replicated, computed here directly with NumPy."""
    rng = np.random.default_rng(0)
    H, W = 37, 52
    a, b = rng.normal(size=(H, W)), rng.normal(size=(H, W))
    vol = correlation(torch.from_numpy(a)[None, None], torch.from_numpy(b)[None, None], 2)[0].numpy()
    bp = np.pad(b, 2, mode="edge")
    for c, (dy, dx) in enumerate((dy, dx) for dy in range(5) for dx in range(5)):
        prod = np.pad(a * bp[dy : dy + H, dx : dx + W], 1, mode="edge")
        mean = sum(prod[i : i + H, j : j + W] for i in range(3) for j in range(3)) / 9
        np.testing.assert_allclose(vol[c], mean, atol=1e-12)


@pytest.mark.parametrize("k", [3, 5, 7])
def test_box_filter_is_opencvs_mean_with_replicated_borders(k):
    import cv2

    from nfvo.flow.nflownet import _box

    x = np.random.default_rng(k).normal(size=(2, 23, 31)).astype(np.float32) * 50
    got = _box(torch.from_numpy(x)[None], k)[0].numpy()
    for c in range(2):
        ref = cv2.blur(x[c], (k, k), borderType=cv2.BORDER_REPLICATE)
        np.testing.assert_allclose(got[c], ref, atol=1e-4)


@settings(max_examples=15, deadline=None)
@given(gain=st.floats(0.7, 1.5), offset=st.floats(-40, 40))
def test_contrast_normalisation_ignores_exposure(gain, offset):
    x = torch.from_numpy(texture())[None, None]
    # an offset cancels exactly; a gain cancels up to the noise floor eps = 2 grey levels of the local contrast
    torch.testing.assert_close(contrast_normalise(x + offset), contrast_normalise(x), atol=2e-3, rtol=0)
    ref = contrast_normalise(x)
    assert (contrast_normalise(gain * x + offset) - ref).abs().mean() < 0.04 * ref.abs().mean()


def _batch(shift, init_zero=True):
    a, b = texture(), texture(shift)
    grad = image_gradient(a)
    g, mag = gradient_direction(grad)
    flow_gt = torch.tensor(shift, dtype=torch.float32).view(1, 2, 1, 1).expand(1, 2, *a.shape)
    mask = torch.from_numpy(mag > 2.0)[None]
    return (torch.from_numpy(a)[None, None], torch.from_numpy(b)[None, None],
            torch.zeros(1, 2, *a.shape) if init_zero else None, flow_gt,
            torch.from_numpy(g).permute(2, 0, 1)[None], mask)


def test_loss_is_the_pee_of_the_projection_and_a_laplace_nll():
    a, b, init, flow_gt, g, mask = _batch((1.5, -0.5))
    flow = torch.zeros_like(flow_gt)
    log_b = torch.full((1, 1, *mask.shape[1:]), np.log(2.0))
    total, pee, nll = nflownet_loss(flow, log_b, flow_gt, g, mask, 0.1)
    e = (flow_gt * g).sum(1).abs()[mask]
    assert pee.item() == pytest.approx(e.mean().item(), rel=1e-5)
    assert nll.item() == pytest.approx((e / 2.0 + np.log(2.0)).mean().item(), rel=1e-5)
    assert total.item() == pytest.approx(pee.item() + 0.1 * nll.item(), rel=1e-6)


def test_tiny_overfit_on_one_synthetic_pair():
    torch.manual_seed(0)
    model = NFlowNet(NFlowNetConfig(init="zero"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    a, b, init, flow_gt, g, mask = _batch((2.5, -1.5))
    losses = []
    for _ in range(40):
        flow, log_b = model(a, b, init)
        loss, pee, _ = nflownet_loss(flow, log_b, flow_gt, g, mask, 0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(pee.item())
    assert losses[-1] < 0.3 * losses[0]


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    model = NFlowNet(NFlowNetConfig(base=16, init="zero")).eval()
    for p in model.parameters():
        p.data.normal_(0, 0.05)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, {"steps": 7, "val_pee": 0.5})
    loaded, meta = load_nflownet(path)
    assert meta == {"steps": 7, "val_pee": 0.5}
    assert loaded.config == model.config
    a, b = torch.rand(1, 1, 33, 47) * 255, torch.rand(1, 1, 33, 47) * 255
    with torch.no_grad():
        for x, y in zip(model(a, b), loaded(a, b), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_bad_checkpoints_are_one_line_model_errors(tmp_path):
    with pytest.raises(ModelError, match="missing.pt: no NFlowNet checkpoint there; check `weights`"):
        read_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="junk.pt: not a readable NFlowNet checkpoint"):
        read_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ModelError, match="no nfvo format tag.*not a NFlowNet checkpoint"):
        read_checkpoint(other)


def test_shipped_checkpoint_is_small_and_documented():
    path = default_weights_path()
    assert path.is_file() and path.stat().st_size <= 12 * 2**20
    model, meta = load_nflownet()
    assert count_parameters(model) <= PAPER_PARAMETERS
    assert {"steps", "wall_s", "val_pee"} <= set(meta)
    assert (path.parent / "NFLOWNET.md").is_file()


def test_estimator_result_is_typed_and_consistent():
    a, b = texture(h=50, w=70), texture((1.2, 0.4), h=50, w=70)
    nf = NormalFlowEstimator("nflownet")(a, b)
    assert nf.n.shape == (50, 70, 2) and nf.n.dtype == np.float32
    assert nf.confidence.shape == (50, 70) and (nf.confidence > 0).all() and (nf.confidence <= 1).all()
    np.testing.assert_allclose(nf.confidence, 1.0 / (1.0 + nf.expected_error), rtol=1e-6)
    assert not nf.n[~nf.mask].any()
    # n is along g: the magnitude property recovers |n|
    np.testing.assert_allclose(np.abs(nf.magnitude), np.linalg.norm(nf.n, axis=-1), atol=1e-5)
    g, mag = gradient_direction(image_gradient(a))
    np.testing.assert_allclose(nf.grad_mag, mag)


def test_estimator_refuses_bad_input():
    with pytest.raises(NfvoError, match="unknown normal-flow method"):
        NormalFlowEstimator("raft")
    with pytest.raises(NfvoError, match="`weights` applies to the nflownet method only"):
        NormalFlowEstimator("classical", weights="x.pt")
    with pytest.raises(NfvoError, match="one size"):
        NormalFlowEstimator("classical")(np.zeros((10, 10)), np.zeros((10, 12)))
