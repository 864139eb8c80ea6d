"""Frame pair -> dense normal flow, by any method: the one entry point the pose stage and the CLI call.

Example::

    est = NormalFlowEstimator("nflownet")          # loads the shipped checkpoint once
    nf = est(frame_i.gray, frame_j.gray)           # NormalFlow: n, g, grad_mag, mask, confidence

The methods themselves, and how to add one, are in :mod:`nfvo.flow.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from nfvo.errors import NfvoError
from nfvo.flow.registry import REGISTRY, flow_method
from nfvo.geometry.warp import gradient_direction, image_gradient, project_on_gradient

DEFAULT_MIN_GRADIENT = 4.0  # grey levels / px below which the gradient direction is noise


@dataclass
class NormalFlow:
    """Dense normal flow of frame i -> i+1 at the input resolution.

    Attributes:
        n: (H, W, 2) float32 normal-flow vectors, pixels, along g; zero where ``mask`` is False.
        g: (H, W, 2) float32 unit gradient direction of frame i (docs/EVALUATION.md gradient).
        grad_mag: (H, W) float32 |grad I| of frame i, grey levels per pixel.
        mask: (H, W) bool, where the normal flow is defined (|grad I| >= min_gradient).
        confidence: (H, W) float32 in (0, 1], higher = more reliable, ``1 / (1 + expected_error)``; None for
            methods without an error model.
        expected_error: (H, W) float32 predicted mean absolute error of n.g in pixels (the Laplace scale b
            of NFlowNet's error head), or None.
        method: the method that produced it.
        flow: (H, W, 2) float32 the optical flow it was projected from (pixels), or None; NaN where the method
            defines none (the ground truth's occluded pixels and those leaving the view).
    """

    n: np.ndarray
    g: np.ndarray
    grad_mag: np.ndarray
    mask: np.ndarray
    confidence: np.ndarray | None
    expected_error: np.ndarray | None
    method: str
    flow: np.ndarray | None = None

    @cached_property
    def magnitude(self) -> np.ndarray:
        """(H, W) float32 signed normal-flow magnitude n.g in pixels (the cheirality layer's n_x); computed once,
        as ``n`` and ``g`` are not changed after construction."""
        return (self.n * self.g).sum(-1)


class NormalFlowEstimator:
    """A reusable normal-flow estimator (holds the method's network and weights, if it has any).

    Args:
        method: one of ``FLOW_METHODS`` (:mod:`nfvo.flow.registry`).
        weights: checkpoint path for a method that takes one (``nflownet``; default: the shipped one).
        min_gradient: |grad I| (grey levels / px) below which the mask is False and n = 0.
    Raises:
        NfvoError for an unknown method; ModelError for an unreadable checkpoint.
    """

    def __init__(self, method: str = "nflownet", weights=None, min_gradient: float = DEFAULT_MIN_GRADIENT):
        entry = flow_method(method)
        if weights is not None and not entry.takes_weights:
            takes = ", ".join(m for m, e in REGISTRY.items() if e.takes_weights)
            raise NfvoError(f"`weights` applies to the {takes} method only, not to {method}")
        self.method = method
        self.min_gradient = float(min_gradient)
        self.optical = entry.optical
        self._flow = entry.build(weights)

    def __call__(self, gray1: np.ndarray, gray2: np.ndarray) -> NormalFlow:
        """Normal flow of frame 1 -> frame 2; gray1, gray2 (H, W) float grey levels 0-255, same size."""
        gray1 = np.asarray(gray1, np.float32)
        gray2 = np.asarray(gray2, np.float32)
        if gray1.shape != gray2.shape or gray1.ndim != 2:
            raise NfvoError(f"frames must be two grey images of one size, got {gray1.shape} and {gray2.shape}")
        grad = image_gradient(gray1)
        g, mag = gradient_direction(grad)
        flow, expected = self._flow(gray1, gray2)
        mask = mag >= self.min_gradient
        n = project_on_gradient(flow, g, mask)
        confidence = None if expected is None else (1.0 / (1.0 + expected)).astype(np.float32)
        # a method that yields normal flow directly has no optical flow to hand on
        return NormalFlow(n, g, mag, mask, confidence, expected, self.method, flow if self.optical else None)


def estimate_normal_flow(gray1, gray2, method: str = "nflownet", *, weights=None,
                         min_gradient: float = DEFAULT_MIN_GRADIENT) -> NormalFlow:
    """One-shot :class:`NormalFlowEstimator` call (loads the model each time; reuse an estimator in loops)."""
    return NormalFlowEstimator(method, weights, min_gradient)(gray1, gray2)
