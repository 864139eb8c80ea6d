"""The pinhole camera: intrinsics, resizing, pixel <-> calibrated coordinates.

Pixels (u, v) have (0, 0) at the centre of the top-left pixel; calibrated x = (u - cx)/fx, y = (v - cy)/fy.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height`` (after any undistortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and np.isfinite([self.fx, self.fy, self.cx, self.cy]).all()):
            raise ValueError(f"invalid intrinsics fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"invalid image size {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int) -> Camera:
        """Square pixels, principal point at the image centre, horizontal field of view ``fov_deg``."""
        f = 0.5 * width / np.tan(np.radians(fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    def resized(self, width: int, height: int) -> Camera:
        """Intrinsics of the same camera after resampling the image to ``width`` x ``height``.

        With pixel centres at integer coordinates, u' = (u + 0.5) s - 0.5 for scale s = new/old.
        """
        sx, sy = width / self.width, height / self.height
        return Camera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )

    def to_calibrated(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixel coordinates -> (..., 2) calibrated coordinates (focal length 1)."""
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) calibrated coordinates -> (..., 2) pixel coordinates."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([xy[..., 0] * self.fx + self.cx, xy[..., 1] * self.fy + self.cy], axis=-1)

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) float64 pixel coordinates (u, v) of every pixel centre."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([u, v], axis=-1)

    def calibrated_grid(self) -> np.ndarray:
        """(H, W, 2) float64 calibrated coordinates (x, y) of every pixel centre."""
        return self.to_calibrated(self.pixel_grid())

    def to_dict(self) -> dict:
        return asdict(self)


def working_camera(camera: Camera, max_width: int, max_height: int) -> Camera:
    """The camera of the frames shrunk to fit in max_width x max_height (aspect kept), or ``camera`` if they fit."""
    s = min(max_width / camera.width, max_height / camera.height)
    if s >= 1:
        return camera
    return camera.resized(max(1, int(round(camera.width * s))), max(1, int(round(camera.height * s))))
