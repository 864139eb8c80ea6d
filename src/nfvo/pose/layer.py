"""What the pose layers take and return: :class:`LayerOptions` (how they solve) and :class:`PoseResult` (their
batched solution and diagnostics), shared by :func:`nfvo.pose.cheirality.cheirality_pose` and
:func:`nfvo.pose.epipolar.epipolar_pose`."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch

from nfvo.pose.penalties import Hinge2, Penalty

METHODS = ("lm", "paper")
MIN_PIXELS = 30


@dataclass
class PoseResult:
    """Output of :func:`cheirality_pose` / :func:`nfvo.pose.epipolar.epipolar_pose`, batched over B pairs.

    Attributes:
        V: (B, 3) unit translation direction, camera frame at t (x right, y down, z forward). For pairs
            flagged ``pure_rotation``, ``no_motion`` or ``too_few_pixels`` it is the normalised start: the data
            do not determine it.
        Omega: (B, 3) rotation, rad/frame, camera frame at t.
        loss: (B,) objective at the solution (weighted mean penalty).
        loss_start: (B,) objective at the start (better of the two signs).
        violation_rate: (B,) weighted fraction of valid pixels with rho < 0 at the solution.
        iterations: (B,) solver iterations.
        converged: (B,) bool, the stopping test was met before the iteration limit.
        sign: (B,) +1 if V lies in the basin of V0, -1 if in that of -V0.
        valid_pixels: (B,) number of pixels used (mask, finite, weight > 0).
        too_few_pixels, no_motion, pure_rotation, bad_start: (B,) bool degeneracy flags.
        reliable: (B,) bool: not degenerate, violation rate <= max_violation and the loss fell.
    """

    V: torch.Tensor
    Omega: torch.Tensor
    loss: torch.Tensor
    loss_start: torch.Tensor
    violation_rate: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    sign: torch.Tensor
    valid_pixels: torch.Tensor
    too_few_pixels: torch.Tensor
    no_motion: torch.Tensor
    pure_rotation: torch.Tensor
    bad_start: torch.Tensor
    reliable: torch.Tensor

    @property
    def degenerate(self) -> torch.Tensor:
        """(B,) bool: any degeneracy flag."""
        return self.too_few_pixels | self.no_motion | self.pure_rotation | self.bad_start

    def __getitem__(self, i) -> dict:
        """Pair i as a dict of Python scalars/lists (for printing / JSON)."""
        return {f.name: getattr(self, f.name)[i].tolist() for f in fields(self)}


@dataclass(frozen=True)
class LayerOptions:
    """How the pose layers solve (:func:`cheirality_pose`, :func:`nfvo.pose.epipolar.epipolar_pose`, the shared
    :func:`solve_pose`).

    Attributes:
        penalty: a :mod:`nfvo.pose.penalties` object, e.g. ``SmoothHinge2(tau=1e-3)``. The cheirality layer
            takes ``Hinge2`` (default: max(0, -rho/s)^2, exactly flat where rho >= 0), ``SmoothHinge2``
            (C-infinity, for second derivatives everywhere), ``L1Hinge``, ``CauchyHinge``, ``Gelu`` (the paper's
            literal choice; biased towards small positive rho); ``tau`` is in units of s = median |n|. The
            epipolar layer takes ``L2`` (its default) or ``Cauchy``.
        method: ``lm`` (default: batched Levenberg-Marquardt on the sphere x R^3) or ``paper`` (alternating
            L-BFGS with strong Wolfe, 100 iterations a block, 300 in all, gradients clipped at 100).
        max_iter: LM iteration limit. tol: relative loss change at which LM stops (None: 1e-10 in float64,
            1e-6 in float32); xtol: step (rad of V, rad/frame of Omega) at which it stops (None: 1e-12 in
            float64, 1e-4 in float32 - far below the accuracy the data allow).
        damping: relative damping of the Hessian in the implicit backward (its condition number is ~1e7).
        min_pixels: fewer valid pixels than this flags ``too_few_pixels`` and returns the start.
        max_violation: ``reliable`` requires a violation rate at the solution at most this.
        pure_rotation_tol: mean |derotated n| / mean |n| below this flags ``pure_rotation`` (V undetermined:
            the normalised start is returned for V).
        no_motion_tol: median |n| at or below this flags ``no_motion`` (V0 direction and Omega = 0 returned).
        sign_ratio: a pair whose start's loss at -V0 is within this ratio of the loss at V0 is solved from
            both signs.
    """

    penalty: Penalty = field(default_factory=Hinge2)
    method: str = "lm"
    max_iter: int = 40
    tol: float | None = None
    xtol: float | None = None
    damping: float = 1e-7
    min_pixels: int = MIN_PIXELS
    max_violation: float = 0.1
    pure_rotation_tol: float = 0.02
    no_motion_tol: float = 1e-9
    sign_ratio: float = 0.5
