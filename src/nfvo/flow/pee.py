"""Projection endpoint error (PEE, pixels) of normal flow, the protocol of docs/EVALUATION.md.

Per pixel |n.g - n_hat.g| with g the unit gradient of frame i (Gaussian 5x5 sigma 1, Sobel / 8), n = (u.g) g
the ground-truth normal flow and n_hat the estimate (normal-flow vectors, or an optical flow projected on g).
Evaluation pixels: valid ground truth whose |grad I| is in the top 30 % of the pair's valid pixels; also
reported on the mask |grad I| > 10 grey levels/px. PEE is pixel-weighted over all pairs of a split.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nfvo.geometry.warp import evaluation_mask, gradient_direction

STRONG_GRADIENT = 10.0  # grey levels / px, the second mask of docs/EVALUATION.md


def projection_error(normal_est: np.ndarray, flow_gt: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """(H, W) |u_gt.g - n_est.g| in pixels.

    Args:
        normal_est: (H, W, 2) estimated normal-flow vectors, pixels (an optical flow gives the same score).
        flow_gt: (H, W, 2) ground-truth optical flow, pixels.
        grad: (H, W, 2) gradient of frame i from :func:`nfvo.geometry.warp.image_gradient`.
    """
    g, _ = gradient_direction(grad)
    return np.abs(((flow_gt - normal_est) * g).sum(-1))


@dataclass
class PEE:
    """Pixel-weighted accumulator of the PEE over pairs, on both masks of the protocol."""

    error_sum: float = 0.0
    count: int = 0
    error_sum_strong: float = 0.0
    count_strong: int = 0
    per_pair: list = field(default_factory=list)

    def add(self, normal_est, flow_gt, valid, grad) -> float:
        """Score one pair (arrays as in :func:`projection_error`, valid (H, W) bool); returns its PEE."""
        err = projection_error(normal_est, flow_gt, grad)
        _, mag = gradient_direction(grad)
        top = evaluation_mask(valid, mag)
        strong = valid & (mag > STRONG_GRADIENT)
        self.error_sum += float(err[top].sum())
        self.count += int(top.sum())
        self.error_sum_strong += float(err[strong].sum())
        self.count_strong += int(strong.sum())
        pair = float(err[top].mean()) if top.any() else float("nan")
        self.per_pair.append(pair)
        return pair

    @property
    def mean(self) -> float:
        """PEE (px) on valid pixels with |grad I| in the pair's top 30 %."""
        return self.error_sum / self.count if self.count else float("nan")

    @property
    def mean_strong(self) -> float:
        """PEE (px) on valid pixels with |grad I| > 10 grey levels/px."""
        return self.error_sum_strong / self.count_strong if self.count_strong else float("nan")
