"""TUM RGB-D: ``rgb.txt`` + ``rgb/``, ``depth.txt`` + ``depth/`` (16-bit PNG, 5000 per metre), ``groundtruth.txt``.

The camera is TUM's published freiburg1/2/3 calibration, told from the folder name
(``rgbd_dataset_freiburg1_rpy``) or, for a renamed folder, from the recording named in ``rgb.txt``'s header
(``# file: 'rgbd_dataset_freiburg1_rpy.bag'``). fr1 and fr2 images and depth are undistorted with TUM's published
coefficients, keeping those intrinsics (fr3 images are already undistorted), rather than taking the ROS default
525 525 319.5 239.5 on raw images; the residual error of that default is what this avoids. Depth and ground
truth are matched to the colour frames by nearest timestamp, within 20 ms and 10 ms.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import (
    DEPTH_MAX_DIFF,
    SYNTH_METADATA,
    Request,
    Source,
    nearest,
    read_ground_truth,
    synth_camera,
)

TUM_DEPTH_FACTOR = 5000.0  # depth PNG units per metre
# TUM RGB-D published colour intrinsics (fx, fy, cx, cy pixels) and distortion (k1 k2 p1 p2 k3);
# fr3 images are already undistorted.
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None),
}


_BAG_LINE = re.compile(r"#\s*file:\s*['\"]?([^'\"\s]+)")


def _read_assoc_list(path: Path) -> tuple[np.ndarray, list[str], str | None]:
    """(N,) float64 seconds and the file names of a TUM ``timestamp filename`` list, in file order, and the
    recording its header names (``# file: 'rgbd_dataset_freiburg1_rpy.bag'``), or None."""
    stamps, names, bag = [], [], None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("#"):
            m = _BAG_LINE.match(line.strip())
            bag = m.group(1) if m and bag is None else bag
            continue
        if not line.strip():
            continue
        parts = line.split()
        try:
            stamps.append(float(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise SequenceError(f"{path}:{n}: expected 'timestamp filename'; fix the line") from None
    return np.asarray(stamps, dtype=np.float64), names, bag


def _tum_camera(root: Path, bag: str | None) -> tuple[str, tuple, tuple | None, str] | None:
    """(freiburgN, intrinsics, distortion, what told it) from the folder name, else the recording's name."""
    for name, told_by in ((root.name, "folder name"), (bag or "", f"rgb.txt's recording {bag}")):
        for key, (k, d) in TUM_CAMERAS.items():
            if key in name:
                return key, k, d, told_by
    return None


def read_tum(root: Path, request: Request) -> Source:
    """A TUM RGB-D sequence folder (the one holding ``rgb.txt``)."""
    if not (root / "rgb.txt").is_file():
        raise SequenceError(f"{root}: no rgb.txt, so not a TUM RGB-D sequence; check the path or `layout`")
    stamps, names, bag = _read_assoc_list(root / "rgb.txt")
    order = np.argsort(stamps, kind="stable")
    stamps, names = stamps[order], [names[i] for i in order]
    depths = None
    if (root / "depth.txt").is_file():
        d_stamps, d_names, _ = _read_assoc_list(root / "depth.txt")
        d_order = np.argsort(d_stamps, kind="stable")
        match = nearest(stamps, d_stamps[d_order], DEPTH_MAX_DIFF)
        depths = [str(root / d_names[d_order[j]]) if j >= 0 else None for j in match]
    K = distortion = K_size = None
    calib_from = ""
    known = _tum_camera(root, bag)
    if known is not None:
        key, K, d, told_by = known
        calib_from = f"TUM {key} published" + ("" if told_by == "folder name" else f" (from {told_by})")
        distortion = ("radtan", np.asarray(d)) if d else None
    synth = synth_camera(root)
    if synth is not None:
        (K, K_size), distortion, calib_from = synth, None, SYNTH_METADATA
    gt = None
    if request.own_gt and (root / "groundtruth.txt").is_file():
        gt = read_ground_truth(root / "groundtruth.txt", "tum", request)
    return Source("tum", root, [str(root / n) for n in names], stamps, "rgb.txt", K=K, K_size=K_size,
                  distortion=distortion, depths=depths, gt=gt, calib_from=calib_from,
                  calib_missing=f"cannot tell the TUM camera (freiburg1/2/3) from the folder name {root.name!r} "
                                f"or a '# file:' line of rgb.txt")
