"""PoseNet: shapes, camera-aware input, Euler conversion against scipy, checkpoint round trip and bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nfvo.errors import ModelError
from nfvo.flow.infer import NormalFlow
from nfvo.geometry.camera import Camera
from nfvo.pose.posenet import (
    GRID,
    SHIPPED,
    NFPoseNet,
    PaperPoseNet,
    euler_xyz_to_rotvec,
    load_posenet,
    nfnet_input,
    save_posenet,
)


def _flow(H=120, W=160, value=2.0):
    g = np.zeros((H, W, 2), np.float32)
    g[..., 0] = 1.0
    return NormalFlow(g * value, g, np.full((H, W), 20, np.float32), np.ones((H, W), bool), None, None, "test")


def test_input_is_calibrated():
    nf = _flow()
    a = nfnet_input(nf, Camera(100.0, 100.0, 79.5, 59.5, 160, 120))
    b = nfnet_input(nf, Camera(200.0, 200.0, 79.5, 59.5, 160, 120))
    assert a.shape == (5, *GRID)
    # the same pixel flow with twice the focal length is half the calibrated flow; coordinates halve too
    np.testing.assert_allclose(b[0], a[0] / 2, rtol=1e-5)
    np.testing.assert_allclose(b[3:], a[3:] / 2, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(a[2], 1.0)
    assert abs(a[3].mean()) < 1e-6 and abs(a[4].mean()) < 1e-6  # centred principal point


def test_euler_xyz_matches_scipy():
    e = np.array([[0.1, -0.2, 0.3], [0.01, 0.02, -0.005]])
    R = Rotation.from_euler("xyz", e)  # extrinsic x, then y, then z: R = Rz Ry Rx
    np.testing.assert_allclose(euler_xyz_to_rotvec(torch.tensor(e)).numpy(), R.as_rotvec(), atol=1e-9)


def test_sizes_and_shapes():
    fast, paper = NFPoseNet(), PaperPoseNet()
    n_fast = sum(p.numel() for p in fast.parameters())
    n_paper = sum(p.numel() for p in paper.parameters())
    assert n_fast < 1_000_000 < 10_000_000 < n_paper
    V, Om = fast.eval()(torch.zeros(2, 5, *GRID))
    assert V.shape == Om.shape == (2, 3)
    V, Om = paper.eval()(torch.zeros(1, 2, 2, 64, 64))
    assert V.shape == Om.shape == (1, 2, 3)


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    model = NFPoseNet().eval()
    path = tmp_path / "p.pt"
    save_posenet(model, path, {"note": "test"})
    pred = load_posenet(path)
    x = torch.from_numpy(nfnet_input(_flow(), Camera(100.0, 100.0, 79.5, 59.5, 160, 120)))[None]
    with torch.inference_mode():
        ref = model(x)
    V, Om = pred.predict(_flow(), Camera(100.0, 100.0, 79.5, 59.5, 160, 120))
    np.testing.assert_allclose(V, ref[0][0].numpy(), atol=2e-2)  # float16 storage
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    with pytest.raises(ModelError, match="not a readable PoseNet"):
        load_posenet(bad)
    torch.save({"kind": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ModelError, match="wrong kind"):
        load_posenet(tmp_path / "other.pt")
    with pytest.raises(ModelError, match="no PoseNet checkpoint"):
        load_posenet(tmp_path / "missing.pt")


def test_shipped_checkpoint_predicts_forward_motion():
    if not SHIPPED.is_file():
        pytest.skip("no shipped PoseNet checkpoint")
    assert SHIPPED.stat().st_size < 3_000_000
    cam = Camera(160.0, 160.0, 159.5, 119.5, 320, 240)
    # radial expansion about the centre: forward motion (V_z > 0)
    uv = cam.pixel_grid() - [cam.cx, cam.cy]
    r = np.linalg.norm(uv, axis=-1, keepdims=True)
    g = (uv / np.maximum(r, 1e-6)).astype(np.float32)
    flow = (uv * 0.03).astype(np.float32)
    n = (flow * g).sum(-1, keepdims=True) * g
    nf = NormalFlow(n, g, np.full(r.shape[:2], 20, np.float32), r[..., 0] > 5, None, None, "test")
    V, Om = load_posenet().predict(nf, cam)
    assert np.isfinite(V).all() and np.isfinite(Om).all()
    assert V[2] > 0 and V[2] > 2 * np.abs(V[:2]).max()


def _exact_pairs(B=3, N=800, seed=0):
    from nfvo.geometry.motion import normal_flow_magnitude

    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(B, N, 2, generator=gen, dtype=torch.float64) * 1.2 - 0.6
    g = torch.nn.functional.normalize(torch.randn(B, N, 2, generator=gen, dtype=torch.float64), dim=-1)
    inv_z = 1 / (1 + 9 * torch.rand(B, N, generator=gen, dtype=torch.float64))
    V = torch.nn.functional.normalize(torch.tensor([[0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.3, 0.0, 1.0]])[:B], dim=1)
    Om = torch.tensor([[0.0, 0.01, 0.0], [0.005, 0.0, 0.0], [0.0, -0.01, 0.002]])[:B]
    n = torch.stack([normal_flow_magnitude(g[b], xy[b], inv_z[b], V[b].double(), Om[b].double()) for b in range(B)])
    return n.float(), g.float(), xy.float(), V.float(), Om.float()


def test_refine_loss_vanishes_at_the_layer_solution_and_reaches_posenet():
    from nfvo.pose.train import refine_loss

    n, g, xy, V, Om = _exact_pairs()
    w = torch.ones_like(n)
    e, frac = refine_loss(V * 0.7, Om, V, Om, n, g, xy, w)  # |V_c| does not matter: only its direction
    assert float(e.max()) < 1e-8 and float(frac.min()) > 0.5
    Vc = (V + torch.tensor([0.1, -0.05, 0.0])).requires_grad_(True)
    Oc = (Om + 0.002).requires_grad_(True)
    e, _ = refine_loss(Vc, Oc, V, Om, n, g, xy, w)
    e.sum().backward()
    assert float(e.detach().min()) > 1e-4
    assert Vc.grad.abs().sum() > 0 and Oc.grad.abs().sum() > 0 and torch.isfinite(Vc.grad).all()


def test_refine_stage_runs_and_writes_a_posenet(tmp_path):
    from nfvo.pose.train import PairSet, RefineConfig, heldout_errors, refine_posenet

    n, g, xy, V, Om = _exact_pairs()
    B, N = n.shape
    data = PairSet(np.random.default_rng(0).normal(size=(B, 5, *GRID)).astype(np.float32), n.numpy(), g.numpy(),
                   xy.numpy(), np.ones((B, N), np.float32), np.concatenate([V.numpy(), Om.numpy()], 1).astype(float),
                   np.array(["synth"] * B))
    res = refine_posenet(RefineConfig(epochs=1, batch=3, max_iter=5, max_rotation_change=None), tmp_path, data=data)
    pred = load_posenet(res.checkpoint)
    assert pred.meta["stage"] == "refine" and pred.meta["refine_examples"]["synth"] == B
    r = heldout_errors(pred, data, max_iter=5)
    assert set(r) == {"all", "synth"} and r["all"]["posenet"]["pairs"] == B
