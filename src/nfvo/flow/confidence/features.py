"""The confidence scorer's input: per-pixel evidence of an optical flow's errors, and the forward-backward baseline.

:func:`flow_features` stacks, per pixel, frame 1, frame 2 warped back by the flow, the signed warp residual,
the residual divided by |grad I| (the linearised normal-flow correction, px), log |grad I|, the coherence of
the local structure tensor (edge vs corner vs flat), log |flow|, log of the flow's spatial derivative (motion
boundaries), whether the flow leaves the image, and the forward-backward inconsistency (its norm and its
component along the gradient). :func:`forward_backward_error` alone is the classical baseline ranking.
"""

from __future__ import annotations

import numpy as np

from nfvo.geometry.warp import gradient_direction, image_gradient, warp_image

FEATURES = ("gray1", "warped2", "residual", "residual_over_grad", "log_grad", "coherence", "log_flow",
            "log_flow_grad", "leaves_image", "log_fb", "log_fb_along_g")


def flow_features(gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
    """The scorer's input, (C, H, W) float32 with C = len(FEATURES), for one frame pair and its optical flow.

    Args:
        gray1, gray2: (H, W) grey levels 0-255 of frames i and i+1.
        flow: (H, W, 2) optical flow of frame i to i+1, pixels (any method).
        flow_bw: (H, W, 2) the same method's flow of frame i+1 to i, pixels (for forward-backward consistency).
    Returns:
        features in the order of ``FEATURES``, each roughly unit-scaled.
    """
    import cv2

    gray1 = np.asarray(gray1, np.float32)
    flow = np.asarray(flow, np.float32)
    h, w = gray1.shape
    warped = warp_image(gray2, flow)
    # global gain/offset match so that exposure jumps of real sequences do not read as flow error
    s1, s2 = gray1.std(), warped.std()
    warped = (warped - warped.mean()) * (s1 / s2 if s2 > 1e-6 else 1.0) + gray1.mean()
    grad = image_gradient(gray1)
    g, mag = gradient_direction(grad)
    fb = flow + warp_image(flow_bw, flow)
    res = cv2.GaussianBlur(warped, (5, 5), 1.0) - cv2.GaussianBlur(gray1, (5, 5), 1.0)
    gxx = cv2.GaussianBlur(grad[..., 0] ** 2, (0, 0), 2.0)
    gyy = cv2.GaussianBlur(grad[..., 1] ** 2, (0, 0), 2.0)
    gxy = cv2.GaussianBlur(grad[..., 0] * grad[..., 1], (0, 0), 2.0)
    tr = gxx + gyy
    disc = np.sqrt(np.maximum((gxx - gyy) ** 2 + 4 * gxy * gxy, 0.0))
    coherence = disc / np.maximum(tr, 1e-3)  # 1: one edge direction (aperture), 0: corner or flat
    fgrad = sum(np.abs(cv2.Sobel(np.ascontiguousarray(flow[..., k]), cv2.CV_32F, dx, 1 - dx, ksize=3)) / 8
                for k in range(2) for dx in (0, 1))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x1, y1 = u + flow[..., 0], v + flow[..., 1]
    leaves = ((x1 < -0.5) | (x1 > w - 0.5) | (y1 < -0.5) | (y1 > h - 0.5)).astype(np.float32)
    feats = [
        gray1 / 255.0 - 0.5,
        warped / 255.0 - 0.5,
        np.clip(res / 32.0, -2, 2),
        np.clip(res / (mag + 1.0), -8, 8) / 4,
        np.log1p(mag) / 3,
        coherence,
        np.log1p(np.linalg.norm(flow, axis=-1)) / 3,
        np.log1p(fgrad),
        leaves,
        np.log1p(np.linalg.norm(fb, axis=-1)),
        np.log1p(np.abs((fb * g).sum(-1))),
    ]
    return np.stack(feats).astype(np.float32)


def forward_backward_error(flow_fw: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
    """|u_fw(x) + u_bw(x + u_fw(x))| (H, W) float32 px: forward-backward inconsistency (higher = worse).

    Args:
        flow_fw: (H, W, 2) flow of frame i to i+1, pixels. flow_bw: (H, W, 2) flow of frame i+1 to i, pixels.
    """
    back = warp_image(flow_bw, flow_fw)
    return np.linalg.norm(flow_fw + back, axis=-1).astype(np.float32)
