"""A new point's inverse depth measured in another frame: a search along its epipolar line, as DSO's immature
points are traced.

A point hosted in frame h at level-0 pixel uv moves, as its inverse depth rho goes from 0 (infinity: the
rotation alone) to ``rho_max``, along its epipolar line in a target frame t. The search evaluates the robust
photometric cost of the point's pattern (the window's residual, :func:`nfvo.pose.direct.residuals.pair_terms`
with the frames' affine brightness) at candidates at most ``step_px`` apart along the line, keeps the best,
requires it to stand out (every other local minimum of the cost farther than ``radius_px`` costs at least
``quality`` times as much: not a repeated texture) and refines it by Gauss-Newton on rho. Its standard deviation
follows DSO's error model of the match (see :class:`SearchOptions`), so that a caller can keep only precise ones.

Why measure rather than copy a new point's depth from its neighbours: points are hosted on high-gradient pixels,
which lie on depth edges, where the neighbours' depth belongs to the other side. On TartanAir P000 with the
true motion the copied depths scattered by 14-44 % (median absolute deviation; 1-4 % searched), and frames
aligned against such noisy depths measure their steps short (errors in the regressor), keyframe after keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.pose.direct.image import BORDER, PATTERN, Pyramid, sample
from nfvo.pose.direct.residuals import (
    PhotometricOptions,
    host_pattern,
    pair_terms,
    project,
    robust_weights,
    warp,
    warped_residuals,
)

LINE_GRID = 257  # rho values per line on which its part inside the target's image is found


@dataclass(frozen=True)
class SearchOptions:
    """``step_px``: the candidates' spacing along the line at most (px), ``max_samples`` per point at most;
    ``radius_px`` and ``quality``: how far (px) another minimum must be and how much more it must cost;
    ``min_length_px``: a line shorter than this (too little parallax) measures nothing; ``iterations`` of the
    Gauss-Newton refinement; ``max_rms`` (grey levels) of the pattern at the result; ``huber`` and
    ``grad_scale`` of :func:`robust_weights`; ``pixel_error`` (px): the match's error along the line where the
    pattern's gradient runs along it, growing as DSO's where the line follows an edge (the aperture problem:
    ``pixel_error`` (1 + (a + b) / a), a and b the pattern's squared gradient along and across the line), which
    sets the returned standard deviation; ``noise_floor`` (grey levels per pattern pixel): a best cost below
    this noise level counts as this level in the quality test."""

    step_px: float = 1.0
    max_samples: int = 96
    radius_px: float = 2.0
    quality: float = 2.0
    min_length_px: float = 2.0
    iterations: int = 3
    max_rms: float = 12.0
    huber: float = PhotometricOptions.huber  # the window's robust cost
    grad_scale: float = PhotometricOptions.grad_scale
    pixel_error: float = 0.2
    noise_floor: float = 1.0


@dataclass(frozen=True)
class DepthSearch:
    """Per point: ``inv_depth`` (N,) in the host (1 / the poses' length unit; NaN where not measured),
    ``std`` (N,) of it from ``pixel_error`` (inf where not measured) and ``length_px`` (N,) of the searched
    line."""

    inv_depth: np.ndarray
    std: np.ndarray
    length_px: np.ndarray


def search_inverse_depths(host: Pyramid, uv: np.ndarray, T_wh: np.ndarray, aff_h: np.ndarray, target: Pyramid,
                          T_wt: np.ndarray, aff_t: np.ndarray, rho_max: float,
                          options: SearchOptions | None = None) -> DepthSearch:
    """Inverse depths of points hosted in ``host`` at level-0 pixels uv (N, 2), searched in ``target``.

    Args:
        host, target: the two frames' pyramids (same camera; level 0 is searched).
        uv: (N, 2) the points' level-0 pixels in the host.
        T_wh, T_wt: (4, 4) camera-to-world poses of host and target; aff_h, aff_t (2,) their (a, b).
        rho_max: the largest inverse depth searched (1 / the poses' length unit).
    """
    opts = options or SearchOptions()
    n = len(uv)
    if n == 0 or not rho_max > 0:
        return DepthSearch(np.full(n, np.nan), np.full(n, np.inf), np.zeros(n))
    camera, planes = target.cameras[0], target.levels[0]
    xbar, host_I, host_ok = host_pattern(host, 0, uv)
    T_th = np.linalg.inv(T_wt) @ T_wh
    rotated = warp(xbar, np.zeros(n), T_th)  # (n, K, 3): R_th xbar, the pattern at infinity
    centre = rotated[:, 4]  # the pattern's centre pixel (PATTERN row 4 is (0, 0))
    t_th = T_th[:3, 3]
    # each line ends at rho_max or where the point would come within a tenth of its depth at infinity of the
    # target's plane (moving towards it from behind the host: the far end lies behind the target)
    top = np.full(n, float(rho_max))
    if t_th[2] < 0:
        top = np.minimum(top, np.maximum(0.9 * centre[:, 2] / -t_th[2], 0.0))
    # the part of each line inside the target's image: its first and last inside point on a fine grid of rho
    grid = np.linspace(0.0, 1.0, LINE_GRID)
    u, v, front = project(camera, centre[:, None] + (top[:, None] * grid)[..., None] * t_th)
    inside = front & (u >= BORDER) & (u <= camera.width - 1 - BORDER) & (v >= BORDER) & (
        v <= camera.height - 1 - BORDER)
    seen = inside.any(1) & (top > 0)
    first = inside.argmax(1)
    last = LINE_GRID - 1 - inside[:, ::-1].argmax(1)
    near, far_end = top * grid[first], top * grid[last]
    uv_line = np.stack([u, v], -1)  # (n, LINE_GRID, 2)
    direction = uv_line[np.arange(n), last] - uv_line[np.arange(n), first]
    length = np.where(seen, np.linalg.norm(direction, axis=1), 0.0)
    M = int(np.clip(np.ceil(length.max() / opts.step_px) + 1, 2, opts.max_samples))
    # (n, M) candidates, evenly in rho
    rho = near[:, None] + (far_end - near)[:, None] * np.linspace(0.0, 1.0, M)[None]
    K = xbar.shape[1]

    def cost_of(r_each: np.ndarray, sel: np.ndarray, jacobians: bool = False):
        """Robust costs (m,) of the selected points' patterns at inverse depths r_each (m,), with their terms."""
        t = pair_terms(camera, planes, xbar[sel], host_I[sel], host_ok[sel], r_each, T_wh, T_wt, aff_h, aff_t,
                       jacobians)
        _, cost = robust_weights(t.r, t.grad_sq, t.valid, opts.huber, opts.grad_scale)
        return cost.sum(1), t

    # every candidate's pattern at once: P = R_th xbar + rho t_th (n, M, K, 3)
    r, valid, grad_sq = warped_residuals(camera, planes, rotated[:, None] + rho[..., None, None] * t_th,
                                         host_I[:, None], host_ok[:, None], aff_h, aff_t)[:3]
    costs = robust_weights(r, grad_sq, valid, opts.huber, opts.grad_scale)[1].sum(-1)
    best = costs.argmin(1)
    spacing = length / (M - 1)  # px between candidates, per point
    radius = np.ceil(opts.radius_px / np.maximum(spacing, 1e-9))
    far = np.abs(np.arange(M)[None] - best[:, None]) > radius[:, None]
    padded = np.pad(costs, ((0, 0), (1, 1)), constant_values=np.inf)
    minimum = (costs <= padded[:, :-2]) & (costs <= padded[:, 2:])
    second = np.where(far & minimum, costs, np.inf).min(1)
    r_best = rho[np.arange(n), best]
    # a best cost below the images' noise is no better than the noise: two such minima are ambiguous
    floor = 0.5 * K * opts.noise_floor**2
    ok = (length >= opts.min_length_px) & (second > opts.quality * np.maximum(costs[np.arange(n), best], floor))
    # Gauss-Newton on rho, kept inside the candidates' cell around the best
    cell = rho[:, 1] - rho[:, 0]
    lo, hi = np.maximum(r_best - cell, 0.0), r_best + cell
    r = r_best.copy()
    sel = np.flatnonzero(ok)
    for _ in range(opts.iterations):
        if not len(sel):
            break
        _, t = cost_of(r[sel], sel, jacobians=True)
        w, _ = robust_weights(t.r, t.grad_sq, t.valid, opts.huber, opts.grad_scale)
        h = (w * t.J_rho**2).sum(1)
        g = (w * t.J_rho * t.r).sum(1)
        r[sel] = np.clip(r[sel] - g / np.maximum(h, 1e-300), lo[sel], hi[sel])
    if len(sel):
        _, t = cost_of(r[sel], sel)
        rms = np.sqrt((t.r**2).sum(1) / np.maximum(t.valid.sum(1), 1))
        ok[sel] &= (t.valid.sum(1) >= K // 2) & (rms <= opts.max_rms)
    # DSO's match error along the line: small where the pattern's gradient runs along it, large where the line
    # follows an edge (the aperture problem); the host's gradients stand in for the target's
    along = (direction / np.maximum(length, 1e-9)[:, None])[:, None, :]  # (n, 1, 2)
    at = np.asarray(uv, np.float64)[:, None, :] + PATTERN[None]
    grad = sample(host.levels[0], at[..., 0], at[..., 1])[0][1:]  # (2, n, K)
    a = ((grad[0] * along[..., 0] + grad[1] * along[..., 1]) ** 2).sum(1)
    b = ((grad[1] * along[..., 0] - grad[0] * along[..., 1]) ** 2).sum(1)
    error_px = opts.pixel_error * (1.0 + (a + b) / np.maximum(a, 1e-300))
    px_per_rho = length / np.maximum(far_end - near, 1e-300)
    std = np.where(ok, error_px / np.maximum(px_per_rho, 1e-300), np.inf)
    return DepthSearch(np.where(ok, r, np.nan), std, length)
