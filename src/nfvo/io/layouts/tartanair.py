"""TartanAir: ``image_left/*_left.png``, ``depth_left/*_left_depth.npy`` (float32 metres), ``pose_left.txt``.

The poses are NED (converted to the camera convention by the trajectory reader), row i is frame i. The camera
is TartanAir's fx = fy = 320, cx = 320, cy = 240 at 640x480 (scaled for a downsized copy, or the one
``nfvo synth`` recorded); timestamps are frame index / fps (10 Hz).
"""

from __future__ import annotations

from pathlib import Path

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import (
    SYNTH_METADATA,
    Request,
    Source,
    natural_key,
    nominal_timestamps,
    read_ground_truth,
    synth_camera,
)

TARTANAIR_INTRINSICS = (320.0, 320.0, 320.0, 240.0)
TARTANAIR_SIZE = (640, 480)  # every TartanAir frame is rendered at this size with these intrinsics


def read_tartanair(root: Path, request: Request) -> Source:
    """A TartanAir trajectory folder (the one holding ``image_left``)."""
    if not (root / "image_left").is_dir():
        raise SequenceError(f"{root}: no image_left folder, so not a TartanAir sequence; check `layout`")
    images = sorted((root / "image_left").glob("*_left.png"), key=lambda p: natural_key(p.name))
    timestamps, rate = nominal_timestamps(len(images), request.fps)
    depths = None
    if (root / "depth_left").is_dir():
        depths = []
        for p in images:
            d = root / "depth_left" / f"{p.stem}_depth.npy"
            depths.append(str(d) if d.is_file() else None)
    gt = None
    if request.own_gt and (root / "pose_left.txt").is_file():
        gt = read_ground_truth(root / "pose_left.txt", "tartanair", request)
    K, K_size, calib_from = TARTANAIR_INTRINSICS, TARTANAIR_SIZE, "TartanAir default"
    synth = synth_camera(root)
    if synth is not None:
        (K, K_size), calib_from = synth, SYNTH_METADATA
    return Source("tartanair", root, [str(p) for p in images], timestamps, f"frame index / {rate:g} Hz", K=K,
                  K_size=K_size, depths=depths, gt=gt, gt_by_index=True, calib_from=calib_from)
