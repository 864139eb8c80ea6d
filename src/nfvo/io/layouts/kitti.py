"""KITTI odometry: ``image_N/*.png``, ``calib.txt`` (``PN:`` rows), ``times.txt``, ``poses/<name>.txt``.

Ground truth lies beside the sequence's folder (``<root>/../poses/<name>.txt``) or two levels up (the official
``dataset/sequences/XX`` + ``dataset/poses/XX.txt``); its row i is frame i. Without ``times.txt`` the frames
are stamped at the nominal 10 Hz, with a warning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nfvo.errors import CalibrationError, SequenceError
from nfvo.io.layouts.base import (
    CALIBRATION_HINT,
    Request,
    Source,
    list_images,
    nominal_timestamps,
    read_ground_truth,
    read_number_column,
)


def _projection_K(calib: Path, camera: int) -> tuple[float, float, float, float] | None:
    """(fx, fy, cx, cy) pixels of the ``P<camera>:`` row of a KITTI ``calib.txt``, or None when absent."""
    for line in calib.read_text().splitlines():
        if line.startswith(f"P{camera}:"):
            try:
                P = np.asarray([float(v) for v in line.split()[1:]], dtype=np.float64).reshape(3, 4)
            except ValueError:
                raise CalibrationError(f"{calib}: bad P{camera}: row; fix it or {CALIBRATION_HINT}") from None
            return P[0, 0], P[1, 1], P[0, 2], P[1, 2]
    return None


def _ground_truth_file(root: Path) -> Path | None:
    for cand in (root.parent / "poses" / f"{root.name}.txt", root.parent.parent / "poses" / f"{root.name}.txt"):
        if cand.is_file():
            return cand
    return None


def read_kitti(root: Path, request: Request) -> Source:
    """A KITTI odometry sequence folder (the one holding ``image_0``)."""
    cams = sorted(int(p.name[6:]) for p in root.glob("image_[0-9]") if p.is_dir())
    camera = request.camera
    if camera is None:
        camera = 0 if 0 in cams or not cams else cams[0]
    image_dir = root / f"image_{camera}"
    if not image_dir.is_dir():
        raise SequenceError(f"{image_dir}: no such folder (cameras here: {cams or 'none'}); pass `camera`")
    images = list_images(image_dir)
    if not images:
        raise SequenceError(f"{image_dir}: no images found; pass a folder of images or a dataset folder")
    calib = root / "calib.txt"
    K = _projection_K(calib, camera) if calib.is_file() else None
    times = root / "times.txt"
    notes: list[str] = []
    if times.is_file():
        timestamps, from_ = read_number_column(times), "times.txt"
        if len(timestamps) != len(images):
            raise SequenceError(
                f"{times} has {len(timestamps)} lines for {len(images)} images in {image_dir}; fix or remove it"
            )
    else:
        timestamps, rate = nominal_timestamps(len(images), request.fps)
        from_ = f"nominal {rate:g} Hz"
        if request.fps is None:
            notes.append(f"{root}: no times.txt; assuming the nominal KITTI rate of {rate:g} Hz (pass `fps`)")
    gt = None
    gt_file = _ground_truth_file(root) if request.own_gt else None
    if gt_file is not None:
        gt = read_ground_truth(gt_file, "kitti", request, times_path=times if times.is_file() else None)
    missing = f"{calib} has no P{camera}: row" if calib.is_file() else "no calib.txt"
    return Source("kitti", root, [str(p) for p in images], timestamps, from_, K=K, gt=gt, gt_by_index=True,
                  calib_from=f"{calib.name} P{camera}" if K else "", calib_missing=missing, notes=notes)
