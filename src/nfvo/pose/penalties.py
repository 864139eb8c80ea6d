"""The penalties of the pose layers, one small object each: phi(z), its derivative and a curvature for LM.

z is a unitless per-pixel residual tensor (any shape). For the cheirality layer z = -rho / s, positive where
depth positivity is violated (:mod:`nfvo.pose.cheirality`); for the epipolar layer z = e / s, signed
(:mod:`nfvo.pose.epipolar`). A penalty is a small frozen object, e.g. ``SmoothHinge2(tau=1e-3)``; ``tau`` is
the softness of the smooth penalties (and the Cauchy scale) in units of z.

Each penalty gives

* ``terms(z)`` -> (phi, phi', c): the value, its derivative, and a non-negative curvature c ~ phi''
  (exactly phi'' where that is non-negative, else a Gauss-Newton-like bound) for the LM normal equations;
* ``value(z)``: phi alone from differentiable torch ops (the implicit backward and L-BFGS use it);
* ``nonnegative``: phi >= 0 everywhere, so that the LM solver may also step on log f.

The registries :data:`CHEIRALITY` (keyed by ``nfvo.choices.PENALTIES``, in that order) and :data:`EPIPOLAR`
map names to penalty classes (:func:`get_penalty` makes one by name). To add one: write its class here, add
its name to ``PENALTIES`` in :mod:`nfvo.choices` (for the cheirality layer) and the class to the registry;
tests/test_pose_penalties.py checks the two agree and differentiates every penalty numerically.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class Penalty(ABC):
    """A penalty phi of a residual z with softness ``tau`` (units of z); subclasses define ``terms`` and
    ``value``."""

    tau: float = 1e-3
    name = ""
    nonnegative = True

    @abstractmethod
    def terms(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(phi(z), phi'(z), c(z)), each like ``z``."""

    @abstractmethod
    def value(self, z: torch.Tensor) -> torch.Tensor:
        """phi(z) like ``z``, differentiable."""


@dataclass(frozen=True)
class Hinge2(Penalty):
    """max(0, z)^2: exactly flat where the constraint holds."""

    name = "hinge2"

    def terms(self, z):
        zp = z.clamp(min=0)
        return zp * zp, 2 * zp, 2.0 * (z > 0).to(z.dtype)

    def value(self, z):
        return z.clamp(min=0).square()


@dataclass(frozen=True)
class Gelu(Penalty):
    """GELU(z), the paper's "negative GELU" of rho taken literally (negative for z < 0: biased towards small
    positive rho). Curvature |phi''| + 1e-6."""

    name = "gelu"
    nonnegative = False

    def terms(self, z):
        cdf = 0.5 * (1 + torch.erf(z / math.sqrt(2)))
        pdf = torch.exp(-0.5 * z * z) / math.sqrt(2 * math.pi)
        return z * cdf, cdf + z * pdf, (pdf * (2 - z * z)).abs() + 1e-6

    def value(self, z):
        return F.gelu(z)


def _soft_hinge(z, tau):
    """h = tau softplus(z / tau) (a smooth max(0, z)), h' = sigmoid(z / tau) and h''."""
    sig = torch.sigmoid(z / tau)
    h = tau * F.softplus(z / tau)
    return h, sig, sig * (1 - sig) / tau


@dataclass(frozen=True)
class SmoothHinge2(Penalty):
    """h^2 with h the soft hinge: C-infinity, for second derivatives everywhere. Curvature exact."""

    name = "smooth_hinge2"

    def terms(self, z):
        h, sig, dsig = _soft_hinge(z, self.tau)
        return h * h, 2 * h * sig, 2 * (sig * sig + h * dsig)

    def value(self, z):
        h = self.tau * F.softplus(z / self.tau)
        return h * h


@dataclass(frozen=True)
class L1Hinge(Penalty):
    """h, the soft hinge itself (a smooth L1 hinge). Curvature max(h'', h' / max(|z|, tau))."""

    name = "l1_hinge"

    def terms(self, z):
        h, sig, dsig = _soft_hinge(z, self.tau)
        return h, sig, torch.maximum(dsig, sig / z.abs().clamp(min=self.tau))

    def value(self, z):
        return self.tau * F.softplus(z / self.tau)


@dataclass(frozen=True)
class CauchyHinge(Penalty):
    """log(1 + h^2) of the soft hinge h. Curvature: the Gauss-Newton part 2 h'^2 / (1 + h^2)."""

    name = "cauchy_hinge"

    def terms(self, z):
        h, sig, _ = _soft_hinge(z, self.tau)
        u = 1 + h * h
        return torch.log(u), 2 * h * sig / u, 2 * sig * sig / u

    def value(self, z):
        h = self.tau * F.softplus(z / self.tau)
        return torch.log1p(h * h)


@dataclass(frozen=True)
class L2(Penalty):
    """z^2, the epipolar layer's least squares."""

    name = "l2"

    def terms(self, z):
        return z * z, 2 * z, torch.full_like(z, 2.0)

    def value(self, z):
        return z * z


@dataclass(frozen=True)
class Cauchy(Penalty):
    """tau^2 log(1 + z^2 / tau^2), robust beyond |z| ~ tau. Curvature 2 / (1 + z^2 / tau^2), the IRLS weight
    phi'(z) / z."""

    tau: float = 0.1
    name = "cauchy"

    def terms(self, z):
        u = 1 + (z / self.tau) ** 2
        return self.tau * self.tau * torch.log(u), 2 * z / u, 2 / u

    def value(self, z):
        return self.tau * self.tau * torch.log(1 + (z / self.tau) ** 2)


CHEIRALITY: dict[str, type[Penalty]] = {p.name: p for p in (SmoothHinge2, Hinge2, L1Hinge, CauchyHinge, Gelu)}
EPIPOLAR: dict[str, type[Penalty]] = {p.name: p for p in (L2, Cauchy)}


def get_penalty(name: str, tau: float | None = None, registry: dict[str, type[Penalty]] = CHEIRALITY) -> Penalty:
    """The penalty called ``name`` in ``registry`` (with its default ``tau`` unless one is given); ValueError
    naming the choices for another name.

    Examples:
        >>> get_penalty("smooth_hinge2", 0.05)
        SmoothHinge2(tau=0.05)
    """
    if name not in registry:
        raise ValueError(f"unknown penalty {name!r}; choose one of {tuple(registry)}")
    return registry[name]() if tau is None else registry[name](tau=tau)
