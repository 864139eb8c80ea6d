"""A plain folder of images in natural order; timestamps from a ``times.txt`` beside them or index / fps.

There is no calibration: the intrinsics come from ``fx``/``fy``/``cx``/``cy`` or ``fov``.
"""

from __future__ import annotations

from pathlib import Path

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import Request, Source, list_images, nominal_timestamps, read_number_column


def read_folder(root: Path, request: Request) -> Source:
    """A folder of images (any name order is resolved naturally: ``img2`` before ``img10``)."""
    if root.is_file():
        raise SequenceError(f"{root}: a file, not a folder of images; check `layout`")
    images = list_images(root)
    times = root / "times.txt"
    notes: list[str] = []
    if times.is_file():
        timestamps, from_ = read_number_column(times), "times.txt"
        if len(timestamps) != len(images):
            raise SequenceError(f"{times} has {len(timestamps)} lines for {len(images)} images; fix or remove it")
    else:
        timestamps, rate = nominal_timestamps(len(images), request.fps)
        from_ = f"frame index / {rate:g} Hz"
        if request.fps is None:
            notes.append(f"{root}: no timestamps; assuming {rate:g} Hz (pass `fps`)")
    return Source("folder", root, [str(p) for p in images], timestamps, from_, notes=notes,
                  calib_missing="no calibration for a plain folder")
