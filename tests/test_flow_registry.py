"""nfvo.flow.registry: one entry per flow method, its flags true to what the method returns, ``auto``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import sinusoid_texture
from nfvo.choices import FLOW_METHODS, TRACK_FLOWS
from nfvo.errors import NfvoError
from nfvo.flow import registry
from nfvo.flow.infer import NormalFlowEstimator


def _pair():
    return (sinusoid_texture((0.0, 0.0), 48, 64, 0).astype(np.float32),
            sinusoid_texture((1.5, -0.5), 48, 64, 0).astype(np.float32))


def test_the_registry_names_exactly_the_flow_methods():
    assert tuple(registry.REGISTRY) == FLOW_METHODS
    assert set(registry.scorable_methods()) == {"classical", "dis-fast", "dis-medium", "farneback"}


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_flags_match_what_the_estimator_returns(method):
    entry = registry.REGISTRY[method]
    nf = NormalFlowEstimator(method)(*_pair())
    assert (nf.flow is not None) == entry.optical
    assert (nf.expected_error is not None) == entry.error_model == (nf.confidence is not None)
    assert nf.method == method and nf.n.shape == (48, 64, 2)


def test_compute_flow_is_the_methods_own_flow():
    from nfvo.flow.classical import classical_flow
    from nfvo.flow.opencv import dis_flow, farneback_flow

    a, b = _pair()
    np.testing.assert_array_equal(registry.compute_flow("dis-medium", a, b), dis_flow(a, b, "medium"))
    np.testing.assert_array_equal(registry.compute_flow("dis-fast", a, b), dis_flow(a, b, "fast"))
    np.testing.assert_array_equal(registry.compute_flow("farneback", a, b), farneback_flow(a, b))
    np.testing.assert_array_equal(registry.compute_flow("classical", a, b), classical_flow(a, b))
    with pytest.raises(NfvoError, match="no optical flow"):
        registry.compute_flow("derivative", a, b)
    with pytest.raises(NfvoError, match="unknown normal-flow method 'raft'"):
        registry.compute_flow("raft", a, b)


def test_estimator_projects_the_registry_flow_on_the_gradient():
    from nfvo.geometry.warp import gradient_direction, image_gradient

    a, b = _pair()
    nf = NormalFlowEstimator("dis-medium")(a, b)
    flow = registry.compute_flow("dis-medium", a, b)
    g, mag = gradient_direction(image_gradient(a))
    mask = mag >= 4.0
    expected = (flow * g).sum(-1, keepdims=True) * g
    np.testing.assert_allclose(nf.n[mask], expected[mask], atol=1e-5)
    assert not nf.n[~mask].any()


def test_auto_resolves_by_the_shipped_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "shipped", lambda name: tmp_path / name)
    assert registry.resolve_flow("auto") == "dis-medium"
    (tmp_path / "nflownet.pt").write_bytes(b"")
    assert registry.resolve_flow("auto") == "nflownet"
    for name in TRACK_FLOWS[1:] + FLOW_METHODS:
        assert registry.resolve_flow(name) == name
    with pytest.raises(NfvoError, match="unknown flow 'raft'"):
        registry.resolve_flow("raft")


def test_importing_the_registry_loads_no_numerics():
    code = ("import sys, nfvo.flow.registry; "
            "print(sorted(m for m in ('numpy', 'torch', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
