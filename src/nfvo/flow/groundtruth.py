"""Normal-flow ground truth of real sequences with depth and poses (TartanAir layout): the accuracy reference.

For a pair (i, i+1): optical flow from frame i's depth and the relative pose ``T_wc(i)^{-1} T_wc(i+1)`` with
the occlusion test against frame i+1's depth (:func:`nfvo.geometry.warp.flow_from_depth`, EVALUATION.md),
then the normal flow n = (u.g) g on the gradient of frame i and the masks, by the same code the synthetic
generator uses (:func:`nfvo.synth.render.normal_flow_truth`). Exact for static scenes with exact depth.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.errors import SequenceError
from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.warp import flow_from_depth, to_gray255
from nfvo.synth.render import MIN_GRADIENT, normal_flow_truth

TARTANAIR_CAMERA = (320.0, 320.0, 320.0, 240.0)  # fx fy cx cy of TartanAir's 640x480 images
SYNTH_METADATA = "nfvo_synth.json"  # written by `nfvo synth`: its camera overrides TartanAir's


@dataclass
class PairGroundTruth:
    """Ground truth of pair (index, index+1).

    flow, normal_flow: (H, W, 2) float32 pixels; grad: (H, W, 2) float32 grey levels/px of frame i (EVALUATION.md
    gradient); grad_mag: (H, W) float32; valid / grad_mask (|grad| >= 10) / eval_mask (top 30 % of valid
    |grad|): (H, W) bool; T_rel: (4, 4) pose of camera i+1 in camera i.
    """

    index: int
    flow: np.ndarray
    valid: np.ndarray
    grad: np.ndarray
    grad_mag: np.ndarray
    normal_flow: np.ndarray
    grad_mask: np.ndarray
    eval_mask: np.ndarray
    T_rel: np.ndarray


def pair_ground_truth(gray0: np.ndarray, depth0: np.ndarray, depth1: np.ndarray, T_rel: np.ndarray,
                      camera: Camera, index: int = 0, min_gradient: float = MIN_GRADIENT) -> PairGroundTruth:
    """Flow, normal flow and masks of one pair from depth and relative pose.

    Args:
        gray0: (H, W) grey levels 0-255 of frame i.
        depth0, depth1: (H, W) z-depth of frames i and i+1, metres.
        T_rel: (4, 4) ``T_wc(i)^{-1} T_wc(i+1)``, camera convention (x right, y down, z forward), metres.
        camera: intrinsics of both frames.
    """
    flow, valid = flow_from_depth(depth0, T_rel, camera, depth_next=depth1)
    t = normal_flow_truth(gray0, flow, valid, min_gradient)
    return PairGroundTruth(index, flow, valid, t.grad, t.grad_mag, t.normal_flow, t.grad_mask, t.eval_mask,
                           np.asarray(T_rel, np.float64))


def warp_back(image1: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Frame i+1 (H, W) sampled at x + flow(x): frame i as predicted by the flow (bilinear), float32."""
    import cv2

    h, w = flow.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(np.asarray(image1, np.float32), u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


@dataclass
class Photometric:
    """|I1 - I0| without warping ("before") and |I1(x + u) - I0(x)| with the flow ("after"), grey levels, over
    the valid pixels of one pair (EVALUATION.md's sanity check of the ground truth quotes the means)."""

    mean_before: float
    mean_after: float
    median_before: float
    median_after: float
    pixels: int


def photometric_check(gray0: np.ndarray, gray1: np.ndarray, flow: np.ndarray, valid: np.ndarray) -> Photometric:
    """Photometric error of frame i+1 warped onto frame i by ``flow`` (H, W, 2 pixels) on ``valid`` (H, W)."""
    if not valid.any():
        nan = float("nan")
        return Photometric(nan, nan, nan, nan, 0)
    before = np.abs(np.asarray(gray1, np.float32) - gray0)[valid]
    after = np.abs(warp_back(gray1, flow) - gray0)[valid]
    return Photometric(float(before.mean()), float(after.mean()), float(np.median(before)),
                       float(np.median(after)), int(valid.sum()))


class TartanAirSequence:
    """Frames, depth and poses of a TartanAir-layout folder (``image_left``, ``depth_left``, ``pose_left.txt``).

    The camera is TartanAir's (fx = fy = 320, cx = 320, cy = 240 at 640x480), or the one recorded in
    ``nfvo_synth.json`` for a sequence written by ``nfvo synth``, or ``camera`` when given.
    """

    def __init__(self, root: str | os.PathLike, camera: Camera | None = None):
        from nfvo.io.trajectory import read_trajectory

        self.root = Path(root)
        images = sorted((self.root / "image_left").glob("*_left.png"))
        if not images:
            raise SequenceError(f"{self.root}: no image_left/*_left.png; pass a TartanAir-layout folder")
        pose_file = self.root / "pose_left.txt"
        if not pose_file.is_file():
            raise SequenceError(f"{pose_file}: missing; ground-truth flow needs the poses")
        self.images = images
        self.depths = [self.root / "depth_left" / f"{p.stem}_depth.npy" for p in images]
        missing = [d for d in self.depths if not d.is_file()]
        if missing:
            raise SequenceError(f"{missing[0]}: missing ({len(missing)} depth files missing); "
                                "ground-truth flow needs depth_left/NNNNNN_left_depth.npy for every frame")
        self.poses = read_trajectory(pose_file, "tartanair").poses
        if len(self.poses) < len(images):
            raise SequenceError(f"{pose_file}: {len(self.poses)} poses for {len(images)} images; one per frame needed")
        first = self._gray(0)
        h, w = first.shape
        self.camera = camera or self._camera(w, h)
        if (self.camera.width, self.camera.height) != (w, h):
            raise SequenceError(f"{images[0]}: {w}x{h} images but the camera is "
                                f"{self.camera.width}x{self.camera.height}; pass the intrinsics of these images")

    def _camera(self, w: int, h: int) -> Camera:
        meta = self.root / SYNTH_METADATA
        if meta.is_file():
            c = json.loads(meta.read_text())["camera"]
            return Camera(c["fx"], c["fy"], c["cx"], c["cy"], w, h)
        cam = Camera(*TARTANAIR_CAMERA, 640, 480)
        return cam if (w, h) == (640, 480) else cam.resized(w, h)

    def __len__(self) -> int:
        return len(self.images)

    def _gray(self, i: int) -> np.ndarray:
        import cv2

        img = cv2.imread(str(self.images[i]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SequenceError(f"{self.images[i]}: cannot decode; the file is corrupt or not an image")
        return to_gray255(img[..., :3] if img.ndim == 3 else img)

    def gray(self, i: int) -> np.ndarray:
        """(H, W) float32 grey levels 0-255 of frame i."""
        return self._gray(i)

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 z-depth of frame i, metres."""
        d = np.load(self.depths[i])
        if d.shape != (self.camera.height, self.camera.width):
            raise SequenceError(f"{self.depths[i]}: depth {d.shape} does not match the images")
        return d.astype(np.float32)

    def relative_pose(self, i: int) -> np.ndarray:
        """(4, 4) ``T_wc(i)^{-1} T_wc(i+1)`` in the camera convention."""
        return inverse(self.poses[i]) @ self.poses[i + 1]

    def pair(self, i: int, min_gradient: float = MIN_GRADIENT) -> PairGroundTruth:
        if not 0 <= i < len(self) - 1:
            raise IndexError(f"pair {i} out of range 0..{len(self) - 2}")
        return pair_ground_truth(self.gray(i), self.depth(i), self.depth(i + 1), self.relative_pose(i),
                                 self.camera, i, min_gradient)

    def pairs(self, start: int = 0, stop: int | None = None) -> Iterator[PairGroundTruth]:
        stop = len(self) - 1 if stop is None else min(stop, len(self) - 1)
        for i in range(start, stop):
            yield self.pair(i)
