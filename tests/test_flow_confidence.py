"""nfvo.flow.confidence and its parts: the learned normal-flow confidence, its baselines, its calibration,
its training, and the ranking metrics of nfvo.metrics.ranking.

How the cheirality layer uses per-pixel weights (pixels of weight 0 leave the solution unchanged; gradcheck of
the implicit backward with weights) is covered by tests/test_pose_cheirality.py:
test_zero_weight_and_masked_pixels_leave_the_solution_unchanged and test_gradcheck_implicit_backward.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nfvo.flow import confidence as C
from nfvo.flow.confidence import train as T
from nfvo.flow.confidence.calibration import Calibration, isotonic_calibration
from nfvo.flow.confidence.features import FEATURES, flow_features, forward_backward_error
from nfvo.metrics.ranking import ause, roc_auc, sparsification

torch = pytest.importorskip("torch")


def _scorer(shipped: bool):
    if shipped:
        if not C.DEFAULT_WEIGHTS.is_file():
            pytest.skip("no shipped confidence weights")
        return C.load_confidence()
    torch.manual_seed(0)
    from nfvo.flow.confidence.net import make_net

    return C.ConfidenceScorer(make_net().eval(), Calibration(), {})


@pytest.mark.parametrize("shipped", [False, True])
@pytest.mark.parametrize("shape", [(37, 53), (61, 29)])
def test_shape_and_range_at_odd_sizes(shipped, shape):
    rng = np.random.default_rng(0)
    g1 = rng.uniform(0, 255, shape).astype(np.float32)
    g2 = np.roll(g1, 1, axis=1)
    flow = rng.normal(0, 2, (*shape, 2)).astype(np.float32)
    expected, conf = _scorer(shipped)(g1, g2, flow, -flow)
    assert expected.shape == shape and conf.shape == shape
    assert expected.dtype == np.float32 and conf.dtype == np.float32
    assert np.isfinite(expected).all() and (expected >= 0).all()
    assert (conf > 0).all() and (conf <= 1).all()
    np.testing.assert_allclose(conf, 1 / (1 + expected), rtol=1e-6)


def test_feature_stack_matches_the_declared_names():
    rng = np.random.default_rng(1)
    g = rng.uniform(0, 255, (20, 24)).astype(np.float32)
    f = flow_features(g, g, np.zeros((20, 24, 2), np.float32), np.zeros((20, 24, 2), np.float32))
    assert f.shape == (len(FEATURES), 20, 24)
    # zero flow between identical frames: no residual, no forward-backward gap, nothing leaves the image
    for name in ("residual", "residual_over_grad", "log_flow", "log_fb", "leaves_image"):
        np.testing.assert_allclose(f[FEATURES.index(name)], 0, atol=1e-5)


@pytest.fixture(scope="module")
def synthetic_pair():
    from nfvo.geometry.lie import inverse
    from nfvo.geometry.warp import flow_from_depth
    from nfvo.synth.dataset import SynthPairs

    p = SynthPairs(4, size=(320, 240), seed=3, data_dir=None).pair(1)
    back, _ = flow_from_depth(p.depth1, inverse(p.T_rel), p.camera, depth_next=p.depth0)
    return p, back


def test_gross_errors_at_known_pixels_are_ranked_lowest(synthetic_pair):
    """Exact flow with 3-8 px errors along the gradient injected at 5 % of the pixels: ROC AUC >= 0.9."""
    from nfvo.flow.infer import DEFAULT_MIN_GRADIENT
    from nfvo.geometry.warp import gradient_direction

    scorer = _scorer(shipped=True)
    p, back = synthetic_pair
    g, mag = gradient_direction(p.grad)
    usable = p.valid & (mag >= DEFAULT_MIN_GRADIENT)
    usable[:8] = usable[-8:] = False
    usable[:, :8] = usable[:, -8:] = False
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(usable)
    pick = rng.choice(len(rows), len(rows) // 20, replace=False)
    bad = np.zeros_like(usable)
    bad[rows[pick], cols[pick]] = True
    flow = p.flow.copy()
    amount = rng.uniform(3, 8, len(pick)) * rng.choice([-1, 1], len(pick))
    flow[rows[pick], cols[pick]] += amount[:, None] * g[rows[pick], cols[pick]]
    expected, conf = scorer(p.image0, p.image1, flow, back)
    auc = roc_auc(expected[usable], bad[usable])
    assert auc >= 0.9, auc
    # the same ranking reversed; float32 rounding of 1 / (1 + e) ties a few neighbouring scores
    assert roc_auc(-conf[usable], bad[usable]) == pytest.approx(auc, abs=1e-6)


def test_sparsification_and_ause_closed_forms():
    err = np.array([4.0, 1.0, 3.0, 2.0])
    keep = np.array([1.0, 0.5, 0.25])
    np.testing.assert_allclose(sparsification(err, err, keep), [2.5, 1.5, 1.0])
    np.testing.assert_allclose(sparsification(err, -err, keep), [2.5, 3.5, 4.0])  # the worst ranking
    assert ause(err, err, keep) == 0.0
    assert ause(err, -err, keep) == pytest.approx((0 + 2 + 3) / 3)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=2, max_size=60), st.integers(0, 2**31 - 1))
def test_oracle_is_the_lower_bound(errors, seed):
    err = np.array(errors)
    other = np.random.default_rng(seed).permutation(len(err)).astype(float)
    assert (sparsification(err, other) >= sparsification(err, err) - 1e-9).all()
    assert ause(err, other) >= -1e-12


def test_roc_auc_against_pairwise_count():
    rng = np.random.default_rng(2)
    s, y = rng.normal(size=40).round(1), rng.random(40) < 0.3
    pos, neg = s[y], s[~y]
    pairs = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    assert roc_auc(s, y) == pytest.approx(pairs)


def test_isotonic_calibration_is_monotone_and_matches_bin_means():
    rng = np.random.default_rng(3)
    b = np.exp(rng.normal(size=20000))
    err = rng.exponential(b)  # Laplace |e| with scale b: E|e| = b
    cal = isotonic_calibration(b, err, bins=16)
    assert np.all(np.diff(cal.error) >= 0)
    mid = np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(cal(mid), mid, rtol=0.15)
    # a decreasing relation is pooled into one flat level (the mean)
    flat = isotonic_calibration(b, 1 / b, bins=8)
    np.testing.assert_allclose(flat.error, np.mean(1 / b), rtol=1e-9)


def test_forward_backward_error_of_consistent_and_inconsistent_flows():
    fw = np.broadcast_to(np.float32([2.0, -1.0]), (30, 40, 2)).copy()
    fb = forward_backward_error(fw, -fw)
    np.testing.assert_allclose(fb, 0, atol=1e-6)
    np.testing.assert_allclose(forward_backward_error(fw, np.zeros_like(fw)), np.sqrt(5), rtol=1e-6)


def test_with_confidence_fills_an_external_normal_flow():
    from nfvo.flow.infer import NormalFlowEstimator

    rng = np.random.default_rng(4)
    g1 = rng.uniform(0, 255, (48, 64)).astype(np.float32)
    g2 = np.roll(g1, 2, axis=1)
    nf = NormalFlowEstimator("dis-fast")(g1, g2)
    assert nf.confidence is None
    out = C.with_confidence(nf, g1, g2, _scorer(shipped=False))
    assert out.confidence.shape == g1.shape and out.expected_error.shape == g1.shape
    assert out.n is nf.n and out.method == "dis-fast"


def test_training_writes_a_loadable_checkpoint(tmp_path):
    cfg = T.ConfidenceTrainConfig(real=None, synth_pairs=1, sources=("dis-fast",), crops_per_item=2, crop=48,
                                  steps=2, batch=2, seed=0)
    result = T.train_confidence(cfg, tmp_path / "c.pt", tmp_path / "log.csv")
    assert result.steps == 2 and (tmp_path / "log.csv").read_text().startswith("step,loss")
    scorer = C.load_confidence(tmp_path / "c.pt")
    assert scorer.meta["steps"] == 2 and scorer.meta["parameters"] <= 50_000


def test_bad_checkpoint_is_a_model_error(tmp_path):
    from nfvo.errors import ModelError

    with pytest.raises(ModelError, match="no confidence checkpoint"):
        C.load_confidence(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="not a readable confidence checkpoint"):
        C.load_confidence(tmp_path / "junk.pt")


def test_cli_registers_and_rejects_overlapping_frames():
    from click.testing import CliRunner

    from nfvo.cli import cli

    r = CliRunner().invoke(cli, ["train", "confidence", "--real", ".", "--train-frames", "0", "70"])
    assert r.exit_code == 2
    assert "overlap" in r.output and "Traceback" not in r.output


def test_training_refuses_a_source_it_cannot_score(tmp_path):
    from nfvo.errors import NfvoError

    for source in ("nflownet", "derivative"):
        cfg = T.ConfidenceTrainConfig(real=None, synth_pairs=1, sources=(source,), steps=1)
        with pytest.raises(NfvoError, match=f"`sources` {source}: the scorer learns classical, dis-fast"):
            T.train_confidence(cfg, tmp_path / "c.pt")
    assert not (tmp_path / "c.pt").exists()


def test_ranking_metrics_need_neither_torch_nor_the_flow_package():
    import subprocess
    import sys

    code = ("import sys, nfvo.metrics.ranking; "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('nfvo.flow')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_with_confidence_refuses_a_flow_without_optical_flow():
    from nfvo.errors import NfvoError
    from nfvo.flow.infer import NormalFlowEstimator

    g1 = np.random.default_rng(5).uniform(0, 255, (32, 40)).astype(np.float32)
    nf = NormalFlowEstimator("derivative")(g1, np.roll(g1, 1, axis=1))
    with pytest.raises(NfvoError, match="derivative yields no optical flow to score"):
        C.with_confidence(nf, g1, np.roll(g1, 1, axis=1), _scorer(shipped=False))
