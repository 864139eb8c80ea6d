"""Calibration of the confidence scorer: its raw Laplace scale b -> the mean normal-flow error of such pixels.

b is mapped by a monotone (isotonic, pool-adjacent-violators) fit on held-out pairs to the *mean absolute
normal-flow error in pixels* of pixels with that score, ``expected_error``. So thresholding ``expected_error
<= 0.3`` keeps pixels whose mean error on the calibration split was at most 0.3 px.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Calibration:
    """Monotone map raw Laplace scale b (px) -> mean |normal-flow error| (px), piecewise linear in log b."""

    log_b: list = field(default_factory=list)
    error: list = field(default_factory=list)

    def __call__(self, b: np.ndarray) -> np.ndarray:
        """Expected error (float32 px, the shape of ``b``) of raw scales ``b`` (px); ``b`` itself when the map
        is empty (an uncalibrated scorer)."""
        if not self.log_b:
            return np.asarray(b, np.float32)
        return np.interp(np.log(np.maximum(b, 1e-6)), self.log_b, self.error).astype(np.float32)


def isotonic_calibration(b: np.ndarray, err: np.ndarray, bins: int = 64) -> Calibration:
    """Fit :class:`Calibration` on raw scales b and true absolute errors (both 1-D, px): the mean error of
    ``bins`` quantile bins of b, made non-decreasing by pool-adjacent-violators (weighted by bin size)."""
    order = np.argsort(b)
    chunks = np.array_split(order, bins)
    xs = [float(np.log(max(np.median(b[c]), 1e-6))) for c in chunks if len(c)]
    blocks = [[float(err[c].mean()), len(c), i, i] for i, c in enumerate(c for c in chunks if len(c))]
    stack: list = []
    for blk in blocks:
        stack.append(blk)
        while len(stack) > 1 and stack[-2][0] > stack[-1][0]:
            m2, n2, _, hi = stack.pop()
            m1, n1, lo, _ = stack.pop()
            stack.append([(m1 * n1 + m2 * n2) / (n1 + n2), n1 + n2, lo, hi])
    ys = np.empty(len(xs))
    for m, _, lo, hi in stack:
        ys[lo:hi + 1] = m
    return Calibration(xs, [float(y) for y in ys])
