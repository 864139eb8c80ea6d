"""Images of the direct solver: the pyramid, bilinear sampling of intensity and gradient, the pixel pattern, and
a gradient-based point selector.

Sampling is the solver's inner loop (every residual of every LM trial): it runs through torch's ``grid_sample``
on float32 planes, about 5x faster than a numpy gather and 1.5-2x faster than on float64 planes (the positions'
float32 rounding, 2e-5 px at 640 px, moves a sample by 1e-3 grey levels at a gradient of 50 per px).

A pyramid level l halves level l-1 with ``cv2.pyrDown`` (5x5 Gaussian, then every other pixel from pixel 0), so
level-l pixel (u, v) sits at level-0 pixel 2^l (u, v): its intrinsics are fx/2^l, fy/2^l, cx/2^l, cy/2^l (not
``Camera.resized``, whose pixel-centre convention belongs to block averaging).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.geometry.camera import Camera

# DSO's 8-pixel residual pattern, (du, dv) pixels of the level it is used on: a sparse diamond of radius 2
PATTERN = np.array([[0, -2], [-1, -1], [1, -1], [-2, 0], [0, 0], [2, 0], [-1, 1], [0, 2]], np.float64)
BORDER = 3.0  # pixels: a sample needs its bilinear cell and the gradient's central differences inside the image
# A clipped pixel does not follow the affine brightness model (an exposure change leaves it at the top of the
# range): no point is hosted within SATURATION_RADIUS pixels (the pattern's reach and its bilinear cell) of a pixel
# at SATURATED grey levels or above. On KITTI's sky-lit frames: ATE 0.166 -> 0.121 m, drift +13.7 -> +10.5 %/100
# frames (medians of seven draws; decisions.md).
SATURATED = 250.0
SATURATION_RADIUS = 3
# px: the Gaussian every pyramid's level 0 is smoothed by. A point's pattern is sampled at whole pixels of its host
# and bilinearly between pixels of its target, which averages the target's texture down by an amount that depends
# on the sub-pixel position: an alignment then fits a gain below the truth and a shift off it (half a pixel on P000's
# rendered texture: gain exp(-0.020), shift +0.043 px; smoothed by 0.5 px, exp(-0.018) and +0.012 px), and the
# window's per-pair direction and rotation carry that error (decisions.md).
SMOOTHING = 0.5


@dataclass(frozen=True)
class Pyramid:
    """Coarse-to-fine images of one frame.

    Attributes:
        levels: per level l, (3, H_l, W_l) float32 planes: intensity in grey levels 0-255, then d/du and d/dv
            in grey levels per level-l pixel (central differences).
        cameras: per level, the pinhole intrinsics of that level's pixels.
    """

    levels: tuple[np.ndarray, ...]
    cameras: tuple[Camera, ...]

    def __len__(self) -> int:
        return len(self.levels)


def level_camera(camera: Camera, level: int, width: int, height: int) -> Camera:
    """Intrinsics of pyramid level ``level`` (pixel (u, v) there is level-0 pixel 2^level (u, v))."""
    s = 0.5**level
    return Camera(camera.fx * s, camera.fy * s, camera.cx * s, camera.cy * s, width, height)


def build_pyramid(gray: np.ndarray, camera: Camera, n_levels: int = 3) -> Pyramid:
    """The pyramid of a grey image (H, W), grey levels 0-255, of a camera with those intrinsics: level 0 is the
    image smoothed by a Gaussian of :data:`SMOOTHING` px."""
    import cv2

    img = np.ascontiguousarray(gray, np.float32)
    if img.shape != (camera.height, camera.width):
        raise ValueError(f"image {img.shape} does not match the camera's {camera.height}x{camera.width}")
    img = cv2.GaussianBlur(img, (0, 0), SMOOTHING)
    levels, cameras = [], []
    for lv in range(n_levels):
        if lv:
            img = cv2.pyrDown(img)
        levels.append(np.stack([img, np.gradient(img, axis=1), np.gradient(img, axis=0)]))
        cameras.append(level_camera(camera, lv, img.shape[1], img.shape[0]))
    return Pyramid(tuple(levels), tuple(cameras))


def sample(planes: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of (C, H, W) planes (float32 as :func:`build_pyramid` makes them, or float64) at pixels
    (u, v) of any shape S, computed in the planes' precision.

    Returns:
        values (C, *S) float64 (zero where invalid) and valid (*S,) bool: finite positions at least
        :data:`BORDER` pixels inside the image.
    """
    import torch

    C, H, W = planes.shape
    valid = (u >= BORDER) & (u <= W - 1 - BORDER) & (v >= BORDER) & (v <= H - 1 - BORDER)
    grid = np.empty(u.shape + (2,), planes.dtype)  # grid_sample's coordinates: -1 and 1 at the outer pixels' centres
    for axis, x, size in ((0, u, W), (1, v, H)):
        x = np.where(valid, x, BORDER)
        x *= 2.0 / (size - 1)
        np.subtract(x, 1.0, out=grid[..., axis], casting="same_kind")
    out = torch.nn.functional.grid_sample(torch.from_numpy(planes)[None], torch.from_numpy(grid.reshape(1, 1, -1, 2)),
                                          mode="bilinear", align_corners=True)
    values = out[0, :, 0].numpy().astype(np.float64).reshape((C,) + u.shape)
    values *= valid
    return values, valid


def select_points(gray: np.ndarray, block: int = 8, min_gradient: float = 8.0,
                  relative: float = 1.5) -> np.ndarray:
    """High-gradient pixels, at most one per ``block`` x ``block`` cell (DSO's pixel selector, one level).

    A cell keeps its strongest pixel when |grad I| (central differences, grey levels/px) exceeds both
    ``min_gradient`` and ``relative`` times the median of the whole image (the texture's own level) and no pixel
    within :data:`SATURATION_RADIUS` of it is clipped (at :data:`SATURATED` grey levels or above).

    Returns:
        (N, 2) float64 integer pixel centres (u, v), at least ``BORDER + 2`` pixels inside the image (the
        pattern's reach); empty on a textureless image.
    """
    img = np.asarray(gray, np.float64)
    mag = np.hypot(np.gradient(img, axis=1), np.gradient(img, axis=0))
    margin = int(BORDER) + 2
    mag[:margin], mag[-margin:], mag[:, :margin], mag[:, -margin:] = 0, 0, 0, 0
    threshold = max(min_gradient, relative * float(np.median(mag)))
    H, W = mag.shape
    hb, wb = H // block, W // block
    cells = mag[: hb * block, : wb * block].reshape(hb, block, wb, block).transpose(0, 2, 1, 3)
    cells = cells.reshape(hb, wb, block * block)
    best = cells.argmax(-1)
    keep = np.take_along_axis(cells, best[..., None], -1)[..., 0] > threshold
    rows, cols = np.nonzero(keep)
    k = best[rows, cols]
    uv = np.stack([cols * block + k % block, rows * block + k // block], axis=1)
    clipped = img >= SATURATED
    if clipped.any():
        import cv2

        reach = np.ones((2 * SATURATION_RADIUS + 1,) * 2, np.uint8)
        near = cv2.dilate(clipped.astype(np.uint8), reach)
        uv = uv[near[uv[:, 1], uv[:, 0]] == 0]
    return uv.astype(np.float64)
