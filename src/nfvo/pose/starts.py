"""Starting points of the cheirality layer, and the batched multi-start solve that picks among them.

Sources of (V0, Omega0), all in the camera frame at t (x right, y down, z forward), Omega in rad/frame:

- ``posenet``: the learned coarse pose (:mod:`nfvo.pose.posenet`), plus the previous pair's solution as a
  second start when there is one.
- ``search``: no learned prior. Translation directions on a Fibonacci half-sphere (the layer tries both signs of
  each start itself); for each, Omega from the pixels whose translational normal flow vanishes (g.A(x).V ~ 0,
  where n = g.B(x).Omega exactly), then the cheirality objective ranks the candidates and the best few go to
  the layer.
- ``constant-velocity``: the previous pair's solution (the first pair falls back to ``search``).
- ``rotation``: the rotation alone that explains the normal flow best (:func:`rotation_start`), with the
  previous pair's direction; what is left when the essential matrix degenerates (almost no translation).
- ``essential``: the five-point essential matrix (OpenCV ``findEssentialMat``, RANSAC, + ``recoverPose``) of the
  normal-flow estimator's own optical flow, taken as correspondences x -> x + u at the most confident pixels on a
  grid. The layer then refines it on the normal flow alone. A correspondence-based start, unlike the paper's.

:func:`solve_multistart` runs the layer once, batched over all starts, and keeps the lowest final loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.motion import gradient_rows


def fibonacci_hemisphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the half-sphere z >= 0 (forward-looking hemisphere)."""
    k = np.arange(count) + 0.5
    z = 1.0 - k / count  # uniform in z over (0, 1]: equal-area
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def rotation_given_translation(n, g, xy, V: np.ndarray, fraction: float = 0.05, ridge: float = 1e-6) -> np.ndarray:
    """Omega (K, 3) rad/frame for each candidate direction V (K, 3), from the pixels where g.A(x).V ~ 0.

    At such pixels the normal flow is purely rotational, n = g.B(x).Omega, whatever the depth; the ``fraction``
    of pixels with the smallest |g.A V| / |g.A| give a 3x3 least-squares problem per candidate.

    Args:
        n: (N,) calibrated normal-flow magnitudes; g: (N, 2) calibrated unit gradients; xy: (N, 2) calibrated.
    """
    a, b = gradient_rows(np.asarray(g, np.float64), np.asarray(xy, np.float64))
    n = np.asarray(n, np.float64)
    ratio = np.abs(V @ a.T) / np.maximum(np.linalg.norm(a, axis=1), 1e-12)  # (K, N)
    m = max(12, int(fraction * len(n)))
    idx = np.argpartition(ratio, min(m, len(n)) - 1, axis=1)[:, :m]  # (K, m)
    B = b[idx]  # (K, m, 3)
    rhs = n[idx]
    BtB = np.einsum("kmi,kmj->kij", B, B) + ridge * np.eye(3)
    Btn = np.einsum("kmi,km->ki", B, rhs)
    return np.linalg.solve(BtB, Btn[..., None])[..., 0]


def rotation_start(n, g, xy, iterations: int = 4) -> np.ndarray:
    """Omega (3,) rad/frame of the rotation alone that explains the normal flow best: n = g.B(x).Omega by
    least squares over the pixels, reweighted for Cauchy (scale: the median residual) so that the translational
    flow of near points counts as outliers. Exact for a pure rotation; the start that still exists when the
    essential matrix does not (a hand-held camera turning fast with a few mm of translation).

    Args:
        n: (N,) calibrated normal-flow magnitudes; g: (N, 2) calibrated unit gradients; xy: (N, 2) calibrated.
    """
    _, b = gradient_rows(np.asarray(g, np.float64), np.asarray(xy, np.float64))
    n = np.asarray(n, np.float64)
    w = np.ones(len(n))
    Om = np.zeros(3)
    for _ in range(iterations):
        bw = b * w[:, None]
        Om = np.linalg.solve(bw.T @ b + 1e-12 * np.eye(3), bw.T @ n)
        r = n - b @ Om
        scale = max(float(np.median(np.abs(r))), 1e-12)
        w = 1.0 / (1.0 + (r / scale) ** 2)
    return Om


def cheirality_loss(n, g, xy, V: np.ndarray, Omega: np.ndarray, weights=None) -> np.ndarray:
    """Weighted mean hinge^2 of -rho / median|n| (K,) for candidates V, Omega (K, 3): the layer's objective."""
    a, b = gradient_rows(np.asarray(g, np.float64), np.asarray(xy, np.float64))
    n = np.asarray(n, np.float64)
    w = np.ones_like(n) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    s = max(float(np.median(np.abs(n))), 1e-12)
    rho = (V @ a.T) * (n[None] - Omega @ b.T)
    return (np.maximum(-rho / s, 0.0) ** 2 * w).sum(1)


def search_starts(n, g, xy, weights=None, *, directions: int = 48, best: int = 3,
                  omega_prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coarse search over translation directions: the ``best`` starts (V0 (K, 3) unit, Omega0 (K, 3) rad/frame).

    Both signs of every direction are scored (the hemisphere grid and its mirror); ``omega_prior`` (3,), when
    given, is scored as the rotation of every direction too.
    """
    H = fibonacci_hemisphere(directions)
    V = np.concatenate([H, -H])
    Om = rotation_given_translation(n, g, xy, V)
    if omega_prior is not None:
        V = np.concatenate([V, V])
        Om = np.concatenate([Om, np.broadcast_to(np.asarray(omega_prior, np.float64), Om.shape)])
    loss = cheirality_loss(n, g, xy, V, Om, weights)
    order = np.argsort(loss)
    picked: list[int] = []
    for i in order:  # distinct directions only: the layer handles the sign
        if all(abs(float(V[i] @ V[j])) < 0.95 for j in picked):
            picked.append(int(i))
        if len(picked) == best:
            break
    return V[picked], Om[picked]


def essential_start(flow: np.ndarray, score: np.ndarray, K: np.ndarray, *, points: int = 1500,
                    threshold_px: float = 0.5, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """(V0 (3,) unit, Omega0 (3,) rad/frame) of a pair from its dense optical flow, or None where it fails.

    Candidate pixels are those with finite flow and ``score`` > 0 (higher = more trusted, e.g. the normal flow's
    confidence, 0 off its mask), on a grid of at most ~4 x ``points`` cells so that the points spread over the
    image; the ``points`` best-scored (ties in a seeded random order) become correspondences x -> x + flow(x)
    for a five-point RANSAC (``threshold_px`` pixels, deterministic for ``seed``) and ``recoverPose``. Frames:
    camera at t, x right, y down, z forward; V is the direction of camera t+1's centre, Omega = log R with R
    camera t+1's orientation (T_rel = T_wc(t)^-1 T_wc(t+1), as everywhere in nfvo).

    Args:
        flow: (H, W, 2) optical flow frame t -> t+1, pixels.
        score: (H, W) per-pixel trust, higher = better; pixels with score <= 0 are never used.
        K: (3, 3) intrinsics of the frames, pixels.
    """
    import cv2

    from nfvo.geometry.lie import so3_log

    H, W = score.shape
    step = max(1, int(np.sqrt(H * W / (4.0 * points))))
    rows, cols = np.mgrid[step // 2:H:step, step // 2:W:step]
    rows, cols = rows.ravel(), cols.ravel()
    s = score[rows, cols]
    ok = (s > 0) & np.isfinite(flow[rows, cols]).all(-1)
    rows, cols, s = rows[ok], cols[ok], s[ok]
    if len(rows) < 16:
        return None
    rng = np.random.default_rng(seed)
    shuffle = rng.permutation(len(s))  # ties (a constant score) must not favour the top rows
    top = shuffle[np.argsort(-s[shuffle], kind="stable")[:points]]
    p0 = np.stack([cols[top], rows[top]], -1).astype(np.float64)
    p1 = p0 + flow[rows[top], cols[top]].astype(np.float64)
    cv2.setRNGSeed(seed)
    try:  # a static pair (no parallax) makes OpenCV raise rather than fail
        E, inl = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=threshold_px)
        if E is None or E.shape != (3, 3):
            return None
        count, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=inl)
    except cv2.error:
        return None
    if count < 16:
        return None
    # recoverPose maps X_t -> X_t+1 = R X_t + t; camera t+1 in camera t's frame is (R^T, -R^T t)
    V = -(R.T @ t).ravel()
    return V / max(float(np.linalg.norm(V)), 1e-12), so3_log(R.T[None])[0]


@dataclass
class Start:
    """Starting points of one pair: V0 (K, 3), Omega0 (K, 3) rad/frame and the name of each (K,)."""

    V: np.ndarray
    Omega: np.ndarray
    names: list[str]


def solve_multistart(sample, start: Start, options=None):
    """Run the cheirality layer from every start in one batch; return (PoseResult, winner index).

    Args:
        sample: :class:`~nfvo.pose.sampling.PixelSample` (calibrated units).
        start: the starts.
        options: :class:`~nfvo.pose.cheirality.LayerOptions` (None: its defaults).
    """
    import torch

    from nfvo.pose.cheirality import LayerOptions, cheirality_pose

    K = len(start.names)
    n = torch.from_numpy(sample.n).expand(K, -1)
    g = torch.from_numpy(sample.g).expand(K, -1, -1)
    xy = torch.from_numpy(sample.xy).expand(K, -1, -1)
    w = torch.from_numpy(sample.weights).expand(K, -1)
    res = cheirality_pose(n, g, xy, torch.from_numpy(start.V).float(), torch.from_numpy(start.Omega).float(),
                          weights=w, options=LayerOptions() if options is None else options)
    loss = torch.where(torch.isfinite(res.loss), res.loss, torch.full_like(res.loss, float("inf")))
    k = int(torch.argmin(loss))
    return res, k
