"""Dense optical flow from depth and relative pose, image gradients, and normal flow from flow.

The protocol of shared/design/EVALUATION.md: flow in pixels of frame i, validity with an occlusion test
against frame i+1's depth, the gradient of the Gaussian-blurred first frame, and n = (u.g) g.
"""

from __future__ import annotations

import functools

import numpy as np

from nfvo.geometry.camera import Camera

MIN_PROJECTED_DEPTH = 0.01  # metres
OCCLUSION_TOLERANCE = 0.05  # relative depth difference against frame i+1


@functools.lru_cache(maxsize=8)
def _grids(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel (u, v) and calibrated (x, y) coordinates of every pixel centre, (H, W) float64 each, read-only."""
    uv = camera.pixel_grid()
    xy = camera.to_calibrated(uv)
    grids = (uv[..., 0], uv[..., 1], xy[..., 0], xy[..., 1])
    for g in grids:
        g.setflags(write=False)
    return grids


def flow_from_depth(
    depth: np.ndarray,
    T_rel: np.ndarray,
    camera: Camera,
    depth_next: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow of frame i to frame i+1 from frame i's depth and the relative pose.

    Args:
        depth: (H, W) z-depth of frame i, metres (non-finite or <= 0 marks no depth).
        T_rel: (4, 4) pose of camera i+1 in camera i's frame, ``T_wc(i)^{-1} T_wc(i+1)``.
        camera: intrinsics of both frames.
        depth_next: optional (H, W) z-depth of frame i+1 for the occlusion test.
    Returns:
        flow (H, W, 2) float32 pixels (u' - u, v' - v), zero where invalid, and valid (H, W) bool.
    """
    depth = np.asarray(depth, dtype=np.float64)
    u, v, x, y = _grids(camera)
    valid = np.isfinite(depth) & (depth > 0)
    Z = np.where(valid, depth, 1.0)
    R, t = np.asarray(T_rel[:3, :3], np.float64), np.asarray(T_rel[:3, 3], np.float64)
    # X1 = R^T (X - t) with X = Z (x, y, 1): component k is Z (R0k x + R1k y + R2k) - (R^T t)_k
    c = R.T @ t
    X1 = [Z * (R[0, k] * x + R[1, k] * y + R[2, k]) - c[k] for k in range(3)]
    z1 = X1[2]
    valid &= z1 > MIN_PROJECTED_DEPTH
    inv_z1 = 1.0 / np.where(valid, z1, 1.0)
    u1 = camera.fx * X1[0] * inv_z1 + camera.cx
    v1 = camera.fy * X1[1] * inv_z1 + camera.cy
    H, W = depth.shape
    valid &= (u1 > -0.5) & (u1 < W - 0.5) & (v1 > -0.5) & (v1 < H - 0.5)
    if depth_next is not None:
        ui = np.clip(np.rint(u1), 0, W - 1).astype(np.intp)
        vi = np.clip(np.rint(v1), 0, H - 1).astype(np.intp)
        d1 = np.asarray(depth_next, dtype=np.float64)[vi, ui]
        with np.errstate(invalid="ignore"):
            valid &= np.isfinite(d1) & (np.abs(z1 - d1) <= OCCLUSION_TOLERANCE * d1)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = np.where(valid, u1 - u, 0.0)
    flow[..., 1] = np.where(valid, v1 - v, 0.0)
    return flow, valid


def to_gray255(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels 0-255 of a uint8/float image, grey or BGR (H, W, 3)."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img.astype(np.float32) if img.dtype != np.uint8 else img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float32)


def image_gradient(gray255: np.ndarray) -> np.ndarray:
    """(H, W, 2) float32 gradient (d/du, d/dv), grey levels per pixel: Gaussian 5x5 sigma 1, Sobel 3x3 / 8."""
    import cv2

    blurred = cv2.GaussianBlur(np.asarray(gray255, dtype=np.float32), (5, 5), 1.0)
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return np.stack([gx, gy], axis=-1)


def gradient_direction(grad: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions g (H, W, 2) and magnitudes |grad I| (H, W) of a gradient field (H, W, 2)."""
    gx, gy, mag = _direction_components(grad, eps)
    g = np.empty(gx.shape + (2,), gx.dtype)
    g[..., 0], g[..., 1] = gx, gy
    return g.astype(np.float32, copy=False), mag.astype(np.float32, copy=False)


def _direction_components(grad: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gx, gy of the unit direction and |grad| (each (H, W)), as ``np.linalg.norm`` and a division give them."""
    grad = np.asarray(grad)
    x, y = grad[..., 0], grad[..., 1]
    mag = x * x
    mag += y * y
    np.sqrt(mag, out=mag)
    den = np.maximum(mag, eps)
    return x / den, y / den, mag


def normal_flow_from_flow(flow: np.ndarray, grad: np.ndarray, min_gradient: float = 1e-3) -> np.ndarray:
    """Normal flow vectors n = (u.g) g (H, W, 2), pixels, of a flow (H, W, 2) on gradient (H, W, 2).

    Zero where |grad I| < ``min_gradient`` grey levels/px (the direction is undefined there).
    """
    gx, gy, mag = _direction_components(grad, 1e-6)
    gx, gy = gx.astype(np.float32, copy=False), gy.astype(np.float32, copy=False)
    flow = np.asarray(flow)
    d = flow[..., 0] * gx
    d += flow[..., 1] * gy
    n = np.empty(d.shape + (2,), np.float32)
    np.multiply(d, gx, out=n[..., 0])
    np.multiply(d, gy, out=n[..., 1])
    n[~(mag.astype(np.float32, copy=False) >= min_gradient)] = 0.0
    return n


def evaluation_mask(valid: np.ndarray, grad_mag: np.ndarray, top_fraction: float = 0.3) -> np.ndarray:
    """Valid pixels whose |grad I| is in the top ``top_fraction`` of the pair's valid pixels (PEE mask)."""
    if not valid.any():
        return valid.copy()
    threshold = np.quantile(grad_mag[valid], 1.0 - top_fraction)
    return valid & (grad_mag >= threshold)
