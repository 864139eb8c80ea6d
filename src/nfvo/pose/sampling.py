"""Pixel selection for the cheirality layer: dense normal flow (pixels) -> a sample in calibrated units.

From pixels to calibrated units (exact for fx != fy). A pixel flow u_px = (fx u_x, fy u_y) where (u_x, u_y) is the
calibrated flow. The image gradient w.r.t. calibrated coordinates is (fx I_u, fy I_v), so the calibrated unit
gradient is ``g_cal = (fx g_u, fy g_v) / k`` with ``k = sqrt(fx^2 g_u^2 + fy^2 g_v^2)`` and (g_u, g_v) the pixel unit
gradient. The calibrated normal-flow magnitude is then

    n_cal = u_cal . g_cal = (u_px,x g_u + u_px,y g_v) / k = (n_px . g_px) / k,

i.e. the pixel magnitude divided by the focal length *along g* (k = f when fx = fy = f). Only the component of the
flow along the gradient is known, and that is exactly what this conversion needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.choices import SCORES, WEIGHTINGS
from nfvo.geometry.camera import Camera

SIGMA_FLOOR_PX = 0.1  # px: no pixel's expected error counts as smaller (the error head's calibration starts there)


@dataclass
class PixelSample:
    """Selected pixels of one pair, calibrated units (what :func:`nfvo.pose.cheirality.cheirality_pose` takes).

    Attributes:
        n: (N,) float32 signed normal-flow magnitude, calibrated units per frame (pixels / focal length along g).
        g: (N, 2) float32 unit gradient direction in calibrated coordinates (frame t).
        xy: (N, 2) float32 calibrated coordinates ((u - cx) / fx, (v - cy) / fy) in frame t.
        weights: (N,) float32 > 0 per-pixel weights (mean 1).
        uv: (N, 2) int pixel coordinates (column, row) of the pixels.
        sigma: (N,) float32 expected |error| of n, calibrated units: (SIGMA_FLOOR_PX + the flow's expected error
            in px) / focal length along g; the floor alone where the flow has no expected error.
    """

    n: np.ndarray
    g: np.ndarray
    xy: np.ndarray
    weights: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.n)


def to_calibrated(magnitude_px: np.ndarray, g_px: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel normal flow -> calibrated (see the module docstring).

    Args:
        magnitude_px: (...) signed normal-flow magnitude n.g, pixels per frame.
        g_px: (..., 2) unit gradient directions in pixel coordinates.
        camera: intrinsics (pixels).
    Returns:
        n_cal (...) calibrated units per frame and g_cal (..., 2) unit directions in calibrated coordinates.
    """
    gx = g_px[..., 0] * camera.fx
    gy = g_px[..., 1] * camera.fy
    k = np.sqrt(gx * gx + gy * gy)
    k = np.where(k > 0, k, 1.0)
    return magnitude_px / k, np.stack([gx / k, gy / k], axis=-1)


def sigma_calibrated(expected_px, g_px: np.ndarray, camera: Camera) -> np.ndarray:
    """Expected |error| of the normal flow in calibrated units (N,) from its expected error in pixels (N,) or None
    (none known), at pixels whose unit pixel gradients are g_px (N, 2): (SIGMA_FLOOR_PX + error) / focal along g,
    the same conversion as the normal flow's own (:func:`to_calibrated`)."""
    err_px = SIGMA_FLOOR_PX + (0.0 if expected_px is None else np.asarray(expected_px, np.float64))
    return to_calibrated(np.broadcast_to(err_px, g_px.shape[:-1]), g_px, camera)[0]


def with_scorer_confidence(nf, gray0: np.ndarray, gray1: np.ndarray, scorer=None):
    """``nf`` itself when its method supplies a confidence (NFlowNet's error head), else a copy scored by the learned
    confidence scorer for external flows (:mod:`nfvo.flow.confidence`; ``scorer`` loaded once by the caller, the
    shipped one when None). Flows without an optical flow to score (``groundtruth`` is exact) are returned as they
    are. gray0, gray1: the (H, W) frames ``nf`` came from."""
    if nf.confidence is not None or nf.flow is None or nf.method == "groundtruth":
        return nf
    from nfvo.flow.confidence import load_confidence, with_confidence

    return with_confidence(nf, gray0, gray1, scorer if scorer is not None else load_confidence())


def sample_pixels(
    nf,
    camera: Camera,
    *,
    max_pixels: int,
    keep: float,
    score: str = "gradient",
    weighting: str = "uniform",
    border: int = 4,
    seed: int = 0,
) -> PixelSample:
    """The pixels the cheirality layer sees, from a dense :class:`~nfvo.flow.infer.NormalFlow`.

    Valid pixels (mask, finite, ``border`` px away from the edges) are ranked by ``score``: ``gradient``
    (|grad I|, the default) or ``confidence`` (NormalFlow.confidence; falls back to gradient when the flow has
    none: give an external flow one first with :func:`with_scorer_confidence`). The best ``keep`` fraction is kept, then at most ``max_pixels`` of those are drawn evenly
    at random (deterministic for ``seed``) so the sample covers the image rather than one strong edge.

    Args:
        nf: NormalFlow with n (H, W, 2) px, g (H, W, 2), grad_mag (H, W), mask (H, W), confidence or None.
        camera: intrinsics of the frames the flow was computed on.
        max_pixels, keep, score, weighting, border, seed: see above; ``weighting`` is ``uniform``,
            ``confidence`` (1 / (1 + expected error)) or ``gradient`` (|grad I| / median). ``max_pixels`` and
            ``keep`` have no default here: the pipeline's are :class:`~nfvo.pipeline.config.TrackConfig`'s.
    Returns:
        :class:`PixelSample` (possibly empty).
    """
    if score not in SCORES:
        raise ValueError(f"unknown score {score!r}; choose one of {SCORES}")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown weighting {weighting!r}; choose one of {WEIGHTINGS}")
    if not 0 < keep <= 1:
        raise ValueError(f"keep must be in (0, 1], got {keep}")
    H, W = nf.mask.shape
    mag_px = nf.magnitude
    valid = nf.mask & np.isfinite(mag_px) & np.isfinite(nf.g).all(-1)
    if border > 0:
        valid[:border] = valid[-border:] = False
        valid[:, :border] = valid[:, -border:] = False
    rows, cols = np.nonzero(valid)
    conf = nf.confidence
    s = conf[rows, cols] if (score == "confidence" and conf is not None) else nf.grad_mag[rows, cols]
    count = len(rows)
    n_keep = int(np.ceil(keep * count))
    if n_keep < count:
        top = np.argpartition(-s, n_keep - 1)[:n_keep]
        rows, cols, s = rows[top], cols[top], s[top]
    if len(rows) > max_pixels:
        pick = np.sort(np.random.default_rng(seed).choice(len(rows), max_pixels, replace=False))
        rows, cols = rows[pick], cols[pick]
    n_cal, g_cal = to_calibrated(mag_px[rows, cols], nf.g[rows, cols], camera)
    sigma = sigma_calibrated(None if nf.expected_error is None else nf.expected_error[rows, cols],
                             nf.g[rows, cols], camera)
    uv = np.stack([cols, rows], axis=-1)
    xy = camera.to_calibrated(uv.astype(np.float64))
    if weighting == "confidence" and conf is not None:
        w = conf[rows, cols].astype(np.float64)
    elif weighting == "gradient":
        w = nf.grad_mag[rows, cols].astype(np.float64)
    else:
        w = np.ones(len(rows))
    w = w / max(float(np.mean(w)), 1e-12) if len(w) else w
    return PixelSample(n_cal.astype(np.float32), g_cal.astype(np.float32), xy.astype(np.float32),
                       w.astype(np.float32), uv, sigma.astype(np.float32))
