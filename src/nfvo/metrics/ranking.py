"""How well a per-pixel score ranks errors: sparsification curves, their AUSE, and ROC AUC. NumPy and SciPy
only (no torch, no flow package), so any score of any method can be judged by the same numbers.

A *badness* score is higher where the error is predicted to be larger (an expected error, a forward-backward
error, -|grad I|); the true error itself is the oracle ranking.
"""

from __future__ import annotations

import numpy as np

KEEP_FRACTIONS = np.linspace(1.0, 0.05, 20)  # sparsification: fractions of pixels kept, best first


def sparsification(err: np.ndarray, badness: np.ndarray, keep=KEEP_FRACTIONS) -> np.ndarray:
    """Mean error of the pixels kept when keeping the fraction ``keep`` with the lowest ``badness``.

    Args:
        err: (N,) true absolute errors (px). badness: (N,) score, higher = predicted worse (e.g. expected
            error, forward-backward error, -|grad I|; ``err`` itself gives the oracle).
        keep: fractions in (0, 1].
    Returns:
        (len(keep),) mean errors.

    Examples:
        >>> sparsification(np.array([4.0, 1.0, 3.0, 2.0]), np.array([4.0, 1.0, 3.0, 2.0]), [1.0, 0.5]).tolist()
        [2.5, 1.5]
    """
    err = np.asarray(err, np.float64)
    order = np.argsort(np.asarray(badness), kind="stable")
    csum = np.cumsum(err[order])
    counts = np.maximum(1, np.rint(len(err) * np.asarray(keep)).astype(int))
    return csum[counts - 1] / counts


def ause(err: np.ndarray, badness: np.ndarray, keep=KEEP_FRACTIONS) -> float:
    """Area under the sparsification error: mean over ``keep`` of (curve of ``badness`` - oracle curve), px.

    Examples:
        >>> ause(np.array([4.0, 1.0, 3.0, 2.0]), np.array([1.0, 4.0, 2.0, 3.0]), [1.0, 0.5])  # the worst order
        1.0
    """
    return float(np.mean(sparsification(err, badness, keep) - sparsification(err, err, keep)))


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` (N,) for labels ``positive`` (N,) bool (Mann-Whitney, ties half)."""
    from scipy.stats import rankdata

    score = np.asarray(score, np.float64)
    positive = np.asarray(positive, bool)
    n1, n0 = int(positive.sum()), int((~positive).sum())
    if n1 == 0 or n0 == 0:
        raise ValueError("roc_auc needs both classes")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
