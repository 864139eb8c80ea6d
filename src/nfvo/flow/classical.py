"""Classical normal flow from image derivatives: the one-step formula and a coarse-to-fine refinement.

The one-step formula n = -I_t grad I / |grad I|^2 only holds for sub-pixel motion. The coarse-to-fine method
makes it usable at several pixels per frame: Gaussian pre-smoothing, an image pyramid, and at each level a few
iterations of warping frame 2 by the current flow and solving the linearised brightness constancy in a small
Gaussian window with Tikhonov regularisation (where the window sees one gradient direction, the solution is
exactly the normal flow; where it sees two, the full flow, which the next warp needs). A global gain/offset
match of frame 2 to frame 1 removes exposure jumps first, and a median filter between iterations removes
outliers. The result is projected onto the gradient of frame 1 (docs/EVALUATION.md protocol).
"""

from __future__ import annotations

import numpy as np

from nfvo.geometry.warp import image_gradient, normal_flow_from_flow


def derivative_normal_flow(gray1: np.ndarray, gray2: np.ndarray, min_gradient: float = 1e-3) -> np.ndarray:
    """One-step derivative normal flow n = -I_t grad I / |grad I|^2, (H, W, 2) float32 pixels.

    Args:
        gray1, gray2: (H, W) grey levels 0-255 of frames i and i+1.
    Returns:
        normal flow vectors in pixels; zero where |grad I| < ``min_gradient`` grey levels/px.
    """
    import cv2

    grad = image_gradient(gray1)
    it = cv2.GaussianBlur(np.asarray(gray2, np.float32), (5, 5), 1.0) - cv2.GaussianBlur(
        np.asarray(gray1, np.float32), (5, 5), 1.0
    )
    mag2 = (grad * grad).sum(-1)
    n = -(it / np.maximum(mag2, 1e-12))[..., None] * grad
    return np.where((mag2 >= min_gradient**2)[..., None], n, 0.0).astype(np.float32)


def _match_brightness(src: np.ndarray, ref: np.ndarray) -> np.ndarray:
    s, r = src.std(), ref.std()
    gain = r / s if s > 1e-6 else 1.0
    return (src - src.mean()) * gain + ref.mean()


def classical_flow(
    gray1: np.ndarray,
    gray2: np.ndarray,
    *,
    presmooth: float = 1.0,
    window_sigma: float = 1.5,
    regularisation: float = 4.0,
    iterations: int = 4,
    min_size: int = 24,
) -> np.ndarray:
    """Coarse-to-fine derivative flow of frame 1 to frame 2, (H, W, 2) float32 pixels (u, v).

    Args:
        gray1, gray2: (H, W) grey levels 0-255.
        presmooth: sigma (px) of the Gaussian applied to both frames first.
        window_sigma: sigma (px) of the Gaussian window of the local least squares at each level.
        regularisation: Tikhonov weight (grey levels^2 per px^2) that keeps the update small where the
            image is flat.
        iterations: warps per pyramid level.
        min_size: the coarsest level's smaller side is at least this many pixels.
    """
    import cv2

    i1 = np.asarray(gray1, np.float32)
    i2 = _match_brightness(np.asarray(gray2, np.float32), i1)
    if presmooth > 0:
        i1 = cv2.GaussianBlur(i1, (0, 0), presmooth)
        i2 = cv2.GaussianBlur(i2, (0, 0), presmooth)
    pyr1, pyr2 = _pyramid(i1, min_size), _pyramid(i2, min_size)
    flow = np.zeros((*pyr1[-1].shape, 2), np.float32)
    for a, b in zip(reversed(pyr1), reversed(pyr2), strict=True):
        h, w = a.shape
        if flow.shape[:2] != (h, w):
            flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR) * np.float32(
                w / flow.shape[1]
            )
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        finest = a is pyr1[0]
        for k in range(iterations):
            if finest and k == iterations - 1:
                # cv2.remap rounds positions to 1/32 px and bilinear blurs sub-pixel warps (together a bias
                # of ~0.02 px): the last warp is a cubic spline at full precision
                from scipy.ndimage import map_coordinates

                bw = map_coordinates(b, [ys + flow[..., 1], xs + flow[..., 0]], order=3, mode="nearest")
            else:
                bw = cv2.remap(b, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            flow = flow + _update(a, bw, window_sigma, regularisation)
            flow = np.stack([cv2.medianBlur(flow[..., k], 5) for k in range(2)], axis=-1)
    return flow.astype(np.float32)


def _pyramid(image: np.ndarray, min_size: int) -> list[np.ndarray]:
    """Gaussian pyramid of ``image``, finest first, halved while the smaller side stays >= ``min_size`` px."""
    import cv2

    pyr = [image]
    while min(pyr[-1].shape) // 2 >= min_size:
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _update(a: np.ndarray, bw: np.ndarray, window_sigma: float, regularisation: float) -> np.ndarray:
    """(H, W, 2) float32 flow update (px) of frame ``a`` to the warped frame ``bw`` (both (H, W) grey levels):
    the linearised brightness constancy solved by Tikhonov-regularised least squares in a Gaussian window."""
    import cv2

    mean = 0.5 * (a + bw)
    ix = cv2.Sobel(mean, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    iy = cv2.Sobel(mean, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    it = bw - a

    def win(x):
        return cv2.GaussianBlur(x, (0, 0), window_sigma)

    sxx, sxy, syy = win(ix * ix) + regularisation, win(ix * iy), win(iy * iy) + regularisation
    bx, by = win(ix * it), win(iy * it)
    det = sxx * syy - sxy * sxy
    du = -(syy * bx - sxy * by) / det
    dv = -(sxx * by - sxy * bx) / det
    return np.stack([du, dv], axis=-1)


def classical_normal_flow(gray1: np.ndarray, gray2: np.ndarray, **kwargs) -> np.ndarray:
    """Coarse-to-fine classical normal flow, (H, W, 2) float32 pixels along the gradient of frame 1."""
    return normal_flow_from_flow(classical_flow(gray1, gray2, **kwargs), image_gradient(gray1))
