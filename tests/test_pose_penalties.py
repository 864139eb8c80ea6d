"""nfvo.pose.penalties: each penalty's derivative and curvature against finite differences of its value, the
registries against nfvo.choices, and the penalties as objects (their softness a field)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nfvo.choices import PENALTIES
from nfvo.pose import penalties as P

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
        P.get_penalty("hinge2", registry=P.EPIPOLAR)


@pytest.mark.parametrize("tau", TAUS)
@pytest.mark.parametrize("name", ALL)
def test_value_and_derivative_against_finite_differences(name, tau):
    pen, Z = ALL[name](tau=tau), _grid(tau)
    phi, dphi, curv = pen.terms(Z)
    np.testing.assert_allclose(phi, pen.value(Z), rtol=1e-12, atol=1e-15)
    d1, _ = _fd(pen.value, Z)
    np.testing.assert_allclose(dphi, d1, rtol=1e-6, atol=1e-8)
    assert torch.isfinite(curv).all() and (curv >= 0).all()
    assert pen.nonnegative == bool((phi >= 0).all())


@pytest.mark.parametrize("tau", TAUS)
def test_curvatures_against_finite_differences(tau):
    """Exact phi'' for hinge2, smooth_hinge2 and l2; |phi''| + 1e-6 for gelu; the IRLS weight phi'/z for
    cauchy; the stated forms of the soft-hinge penalties from finite differences of the soft hinge h itself."""
    Z = _grid(tau)
    pens = {name: cls(tau=tau) for name, cls in ALL.items()}
    first = {name: _fd(pen.value, Z)[0] for name, pen in pens.items()}
    second = {name: _fd(pen.value, Z)[1] for name, pen in pens.items()}
    curv = {name: pen.terms(Z)[2] for name, pen in pens.items()}
    for name in ("hinge2", "smooth_hinge2", "l2"):
        np.testing.assert_allclose(curv[name], second[name], rtol=1e-4, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(curv["gelu"], second["gelu"].abs() + 1e-6, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(curv["cauchy"], first["cauchy"] / Z, rtol=1e-5, atol=1e-8)
    dh, d2h = _fd(P.L1Hinge(tau=tau).value, Z)
    h = P.L1Hinge(tau=tau).value(Z)
    np.testing.assert_allclose(curv["l1_hinge"], torch.maximum(d2h, dh / Z.abs().clamp(min=tau)), rtol=1e-4,
                               atol=1e-4)
    np.testing.assert_allclose(curv["cauchy_hinge"], 2 * dh**2 / (1 + h * h), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("name", PENALTIES)
def test_a_penalty_by_name_is_its_object(name):
    z = torch.linspace(-2, 2, 41, dtype=torch.float64)
    by_name, obj = P.get_penalty(name, 0.1), P.CHEIRALITY[name](tau=0.1)
    assert by_name == obj and by_name.tau == 0.1 and P.get_penalty(name).tau == 1e-3
    for a, b in zip(by_name.terms(z), obj.terms(z), strict=True):
        assert torch.equal(a, b)
    if name not in ("hinge2", "gelu"):  # neither has a softness
        assert not torch.equal(by_name.value(z), P.get_penalty(name, 0.5).value(z))
