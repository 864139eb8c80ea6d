"""Dense optical flow from depth and relative pose, image gradients, and normal flow from flow.

The protocol of docs/EVALUATION.md: flow in pixels of frame i, validity with an occlusion test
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
    """Unit directions g (H, W, 2) and magnitudes |grad I| (H, W) of a gradient field (H, W, 2), float32."""
    grad = np.asarray(grad)
    x, y = grad[..., 0], grad[..., 1]
    mag = x * x
    mag += y * y
    np.sqrt(mag, out=mag)
    den = np.maximum(mag, eps)
    g = np.empty(x.shape + (2,), x.dtype)
    np.divide(x, den, out=g[..., 0])
    np.divide(y, den, out=g[..., 1])
    return g.astype(np.float32, copy=False), mag.astype(np.float32, copy=False)


def warp_image(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image`` sampled at x + flow(x) (bilinear, border replicated), float32 of image's shape.

    Args:
        image: (H, W) or (H, W, C) values on frame i+1's pixel grid (an image, or a field such as a flow).
        flow: (H, W, 2) flow of frame i to i+1, pixels.
    Returns:
        frame i's view of ``image``: what the flow predicts frame i to be.
    """
    import cv2

    h, w = flow.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(np.ascontiguousarray(image, np.float32), u + flow[..., 0], v + flow[..., 1],
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def project_on_gradient(flow: np.ndarray, g: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normal-flow vectors n = (u.g) g (H, W, 2) float32, pixels, of a flow u (H, W, 2) on unit gradient
    directions g (H, W, 2); zero where ``mask`` (H, W) is False."""
    d = flow[..., 0] * g[..., 0]
    d += flow[..., 1] * g[..., 1]
    if mask is not None:
        d = np.where(mask, d, 0.0)
    n = np.empty(d.shape + (2,), np.float32)
    np.multiply(d, g[..., 0], out=n[..., 0])
    np.multiply(d, g[..., 1], out=n[..., 1])
    return n


def normal_flow_from_flow(flow: np.ndarray, grad: np.ndarray, min_gradient: float = 1e-3) -> np.ndarray:
    """Normal flow vectors n = (u.g) g (H, W, 2), pixels, of a flow (H, W, 2) on gradient (H, W, 2).

    Zero where |grad I| < ``min_gradient`` grey levels/px (the direction is undefined there).
    """
    g, mag = gradient_direction(grad)
    return project_on_gradient(np.asarray(flow), g, mag >= min_gradient)


def evaluation_mask(valid: np.ndarray, grad_mag: np.ndarray, top_fraction: float = 0.3) -> np.ndarray:
    """Valid pixels whose |grad I| is in the top ``top_fraction`` of the pair's valid pixels (PEE mask)."""
    if not valid.any():
        return valid.copy()
    threshold = np.quantile(grad_mag[valid], 1.0 - top_fraction)
    return valid & (grad_mag >= threshold)
