"""Normal-flow ground truth of real sequences with depth and poses (TartanAir layout): the accuracy reference, and
its export to files (`nfvo gt-flow`).

For a pair (i, i+1): optical flow from frame i's depth and the relative pose ``T_wc(i)^{-1} T_wc(i+1)`` with
the occlusion test against frame i+1's depth (:func:`nfvo.geometry.warp.flow_from_depth`, docs/EVALUATION.md),
then the normal flow n = (u.g) g on the gradient of frame i and the masks, by the same code the synthetic
generator uses (:func:`nfvo.synth.render.normal_flow_truth`). Exact for static scenes with exact depth.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.errors import SequenceError
from nfvo.flow.infer import DEFAULT_MIN_GRADIENT, NormalFlow
from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.warp import flow_from_depth, warp_image
from nfvo.synth.render import MIN_GRADIENT, normal_flow_truth


@dataclass
class PairGroundTruth:
    """Ground truth of pair (index, index+1).

    flow, normal_flow: (H, W, 2) float32 px; grad: (H, W, 2) float32 grey levels/px of frame i (docs/EVALUATION.md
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


def normal_flow_from_depth(gray0: np.ndarray, depth0: np.ndarray, depth1: np.ndarray, T_rel: np.ndarray,
                           camera: Camera, min_gradient: float = DEFAULT_MIN_GRADIENT):
    """The pair's exact normal flow as the estimators give theirs (:class:`~nfvo.flow.infer.NormalFlow`, mask
    ``min_gradient``, by default the estimators' threshold): an upper bound for the pipeline.

    Arguments as in :func:`pair_ground_truth`. The optical ``flow`` is NaN where none is defined (occluded,
    leaving the view): a zero there would read as a standing pixel to whatever tracks points by it."""
    from nfvo.geometry.warp import gradient_direction, project_on_gradient

    gt = pair_ground_truth(gray0, depth0, depth1, T_rel, camera, min_gradient=min_gradient)
    g, mag = gradient_direction(gt.grad)
    n = project_on_gradient(gt.flow, g, gt.grad_mask)
    flow = np.where(gt.valid[..., None], gt.flow, np.float32(np.nan))
    return NormalFlow(n, g, mag, gt.grad_mask, None, None, "groundtruth", flow)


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


@dataclass
class Photometric:
    """|I1 - I0| without warping ("before") and |I1(x + u) - I0(x)| with the flow ("after"), grey levels, over
    the valid pixels of one pair (docs/EVALUATION.md's sanity check of the ground truth quotes the means)."""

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
    after = np.abs(warp_image(gray1, flow) - gray0)[valid]
    return Photometric(float(before.mean()), float(after.mean()), float(np.median(before)),
                       float(np.median(after)), int(valid.sum()))


class TartanAirSequence:
    """Frames, depth and poses of a sequence with both (TartanAir layout, or any layout ``open_sequence`` reads
    with depth and ground truth, e.g. a TUM-layout folder written by ``nfvo synth``).

    The camera is the reader's (TartanAir's fx = fy = 320, cx = 320, cy = 240 at 640x480, scaled to the image
    size; the one in ``nfvo_synth.json`` for a generated sequence), or ``camera`` when given.
    """

    def __init__(self, root: str | os.PathLike, camera: Camera | None = None):
        from nfvo.io.sequences import open_sequence

        overrides = {} if camera is None else {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy}
        self.sequence = open_sequence(root, **overrides)
        self.root = Path(self.sequence.path)
        if not self.sequence.has_depth:
            raise SequenceError(f"{self.root}: no depth maps (depth_left/NNNNNN_left_depth.npy or depth/); "
                                "ground-truth flow needs depth for every frame")
        if self.sequence.gt_frames < len(self.sequence):
            raise SequenceError(f"{self.sequence.gt_path or self.root}: ground truth covers "
                                f"{self.sequence.gt_frames} of {len(self.sequence)} frames; one pose per frame needed")
        self.camera = self.sequence.camera
        self.poses = self.sequence.ground_truth.poses

    def __len__(self) -> int:
        return len(self.sequence)

    @functools.lru_cache(maxsize=4)  # noqa: B019 - a pair reads frames i and i+1 several times
    def _frame(self, i: int):
        frame = self.sequence[i]
        if frame.depth is None:
            raise SequenceError(f"{frame.path}: its depth map is missing or unreadable")
        return frame

    def gray(self, i: int) -> np.ndarray:
        """(H, W) float32 grey levels 0-255 of frame i."""
        return self._frame(i).gray

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 z-depth of frame i, metres (NaN where unknown)."""
        return self._frame(i).depth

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


# ------------------------------------------------------------------------------------------------ export
def preview_image(normal_flow, valid, gray0, max_flow: float):
    """BGR uint8 picture: frame i in grey, valid normal flow ((H, W, 2) pixels of frame i) coloured by direction
    (hue) and length (value, full at ``max_flow`` px)."""
    import cv2

    mag, ang = cv2.cartToPolar(np.ascontiguousarray(normal_flow[..., 0]), np.ascontiguousarray(normal_flow[..., 1]))
    hsv = np.zeros(normal_flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(max_flow, 1e-6) * 255, 0, 255).astype(np.uint8)
    colour = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    grey = cv2.cvtColor(np.clip(gray0, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR) // 2
    shown = valid & (mag > 0.05)
    return np.where(shown[..., None], colour, grey)


def export_pairs(sequence, folder, pairs, optical: bool, png: bool, on_pair=None) -> list[dict]:
    """Write the ground truth of ``pairs`` (indices i of pairs (i, i+1) of a :class:`TartanAirSequence`) into
    ``folder``: NNNNNN.npy (normal flow, pixels), NNNNNN_valid.png, with ``optical`` NNNNNN_flow.npy, with ``png``
    a colour preview (:func:`preview_image`); one row of figures per pair (flows in pixels, grey levels).
    ``on_pair(done)`` is called after each pair."""
    import cv2

    rows = []
    for i in pairs:
        gt = sequence.pair(i)
        g0, g1 = sequence.gray(i), sequence.gray(i + 1)
        check = photometric_check(g0, g1, gt.flow, gt.valid)
        np.save(folder / f"{i:06d}.npy", gt.normal_flow)
        cv2.imwrite(str(folder / f"{i:06d}_valid.png"), gt.valid.astype(np.uint8) * 255)
        if optical:
            np.save(folder / f"{i:06d}_flow.npy", gt.flow)
        mag = np.linalg.norm(gt.flow, axis=-1)[gt.valid]
        if png:
            top = float(np.percentile(mag, 95)) if mag.size else 1
            cv2.imwrite(str(folder / f"{i:06d}_preview.png"), preview_image(gt.normal_flow, gt.grad_mask, g0, top))
        rows.append({"pair": i, "valid_fraction": float(gt.valid.mean()),
                     "mean_flow_px": float(mag.mean()) if mag.size else float("nan"),
                     "photometric_mean_before": check.mean_before, "photometric_mean_after": check.mean_after,
                     "photometric_median_before": check.median_before,
                     "photometric_median_after": check.median_after})
        if on_pair is not None:
            on_pair(len(rows))
    return rows


def export_summary(sequence, out, rows: list[dict]) -> dict:
    """The summary.json of an export: the sequence, its camera, the mean figures of ``rows`` and the rows."""
    cam = sequence.camera
    return {
        "sequence": str(sequence.root), "out": str(out), "pairs": len(rows), "camera": cam.to_dict(),
        "mean_flow_px": float(np.nanmean([r["mean_flow_px"] for r in rows])),
        "valid_fraction": float(np.mean([r["valid_fraction"] for r in rows])),
        "photometric_mean_before": float(np.nanmean([r["photometric_mean_before"] for r in rows])),
        "photometric_mean_after": float(np.nanmean([r["photometric_mean_after"] for r in rows])),
        "photometric_median_before": float(np.nanmedian([r["photometric_median_before"] for r in rows])),
        "photometric_median_after": float(np.nanmedian([r["photometric_median_after"] for r in rows])),
        "per_pair": rows,
    }
