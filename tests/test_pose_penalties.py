"""nfvo.pose.penalties: each penalty's derivative and curvature against finite differences of its value, the
registries against nfvo.choices, and the old string entry points of the layers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nfvo.choices import PENALTIES
from nfvo.pose import penalties as P
from nfvo.pose.cheirality import penalty_terms, penalty_value

ALL = {**P.CHEIRALITY, **P.EPIPOLAR}
TAUS = (0.05, 0.5)
H = 1e-5


def _grid(tau):
    """z in [-3, 3] away from the hinge's kink at 0 (phi'' jumps) and from z = 20 tau, where torch's softplus
    switches to its linear branch (a 1e-10 step that finite differences would read as a slope)."""
    z = torch.linspace(-3, 3, 601, dtype=torch.float64)
    return z[(z.abs() > 1e-3) & ((z / tau - 20).abs() > 1e-2)]


def _fd(f, z):
    """Central first and second differences of f at z (float64)."""
    return (f(z + H) - f(z - H)) / (2 * H), (f(z + H) - 2 * f(z) + f(z - H)) / (H * H)


def test_registries_name_the_choices():
    assert tuple(P.CHEIRALITY) == PENALTIES
    assert tuple(P.EPIPOLAR) == ("l2", "cauchy")
    with pytest.raises(ValueError, match="unknown penalty 'relu'; choose one of \\('smooth_hinge2'"):
        P.get_penalty("relu")
    with pytest.raises(ValueError, match="choose one of \\('l2', 'cauchy'\\)"):
        P.get_penalty("hinge2", P.EPIPOLAR)


@pytest.mark.parametrize("tau", TAUS)
@pytest.mark.parametrize("name", ALL)
def test_value_and_derivative_against_finite_differences(name, tau):
    pen, Z = ALL[name], _grid(tau)
    phi, dphi, curv = pen.terms(Z, tau)
    np.testing.assert_allclose(phi, pen.value(Z, tau), rtol=1e-12, atol=1e-15)
    d1, _ = _fd(lambda z: pen.value(z, tau), Z)
    np.testing.assert_allclose(dphi, d1, rtol=1e-6, atol=1e-8)
    assert torch.isfinite(curv).all() and (curv >= 0).all()
    assert pen.nonnegative == bool((phi >= 0).all())


@pytest.mark.parametrize("tau", TAUS)
def test_curvatures_against_finite_differences(tau):
    """Exact phi'' for hinge2, smooth_hinge2 and l2; |phi''| + 1e-6 for gelu; the IRLS weight phi'/z for
    cauchy; the stated forms of the soft-hinge penalties from finite differences of the soft hinge h itself."""
    Z = _grid(tau)
    first = {name: _fd(lambda z, p=pen: p.value(z, tau), Z)[0] for name, pen in ALL.items()}
    second = {name: _fd(lambda z, p=pen: p.value(z, tau), Z)[1] for name, pen in ALL.items()}
    curv = {name: pen.terms(Z, tau)[2] for name, pen in ALL.items()}
    for name in ("hinge2", "smooth_hinge2", "l2"):
        np.testing.assert_allclose(curv[name], second[name], rtol=1e-4, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(curv["gelu"], second["gelu"].abs() + 1e-6, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(curv["cauchy"], first["cauchy"] / Z, rtol=1e-5, atol=1e-8)
    dh, d2h = _fd(lambda z: P.L1Hinge().value(z, tau), Z)
    h = P.L1Hinge().value(Z, tau)
    np.testing.assert_allclose(curv["l1_hinge"], torch.maximum(d2h, dh / Z.abs().clamp(min=tau)), rtol=1e-4,
                               atol=1e-4)
    np.testing.assert_allclose(curv["cauchy_hinge"], 2 * dh**2 / (1 + h * h), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("name", PENALTIES)
def test_the_string_entry_points_are_the_objects(name):
    z = torch.linspace(-2, 2, 41, dtype=torch.float64)
    for a, b in zip(penalty_terms(z, name, 0.1), P.CHEIRALITY[name].terms(z, 0.1), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(penalty_value(z, name, 0.1), P.CHEIRALITY[name].value(z, 0.1))
