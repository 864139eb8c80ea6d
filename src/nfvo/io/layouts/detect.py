"""Which layout a path holds, from the files in it (no file is parsed)."""

from __future__ import annotations

import os
import re
from pathlib import Path

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import IMAGE_SUFFIXES, VIDEO_SUFFIXES, list_images


def _kitti_dataset_sequence(path: Path) -> Path | None:
    """The one sequence of a KITTI dataset root (``<path>/sequences/XX``), or None when it has none."""
    seqs = sorted(p for p in (path / "sequences").iterdir() if p.is_dir())
    if len(seqs) > 1:
        raise SequenceError(f"{path}: a KITTI dataset of {len(seqs)} sequences; pass one, e.g. {seqs[0]}")
    return seqs[0] if seqs else None


def detect_layout(path: str | os.PathLike) -> tuple[str, Path]:
    """The layout of a sequence path and the root it reads from (an ``image_0`` folder gives its KITTI parent).

    Raises SequenceError when the path is missing or holds nothing readable.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such file or folder; check the path")
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            raise SequenceError(f"{path}: a single image, not a sequence; pass the folder that holds the images")
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise SequenceError(f"{path}: a file that is not a video ({path.suffix or 'no extension'}; videos end "
                                f"in {', '.join(sorted(VIDEO_SUFFIXES))}); pass a folder of images or a video, or "
                                "`layout` video if it is one")
        return "video", path
    if re.fullmatch(r"image_\d", path.name) and (path.parent / "calib.txt").is_file():
        return "kitti", path.parent
    if path.name == "image_left" and (path.parent / "pose_left.txt").is_file():
        return "tartanair", path.parent
    if any((path / f"image_{i}").is_dir() for i in range(4)):
        return "kitti", path
    if (path / "sequences").is_dir():
        seq = _kitti_dataset_sequence(path)
        if seq is not None:
            return detect_layout(seq)
    if (path / "rgb.txt").is_file():
        return "tum", path
    tum_files = [n for n in ("depth.txt", "groundtruth.txt") if (path / n).is_file()]
    if (path / "rgb").is_dir() and tum_files:
        raise SequenceError(f"{path}: a TUM RGB-D folder (rgb/, {tum_files[0]}) without rgb.txt, which lists the "
                            "frames and their timestamps; restore rgb.txt from the dataset's archive")
    if (path / "image_left").is_dir():
        return "tartanair", path
    if any((c / "data.csv").is_file() for c in (path / "mav0" / "cam0", path / "cam0", path)):
        return "euroc", path
    if path.name == "data" and (path.parent / "data.csv").is_file():
        return "euroc", path.parent
    if list_images(path):
        return "folder", path
    videos = [p for p in path.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES]
    hint = f" (it holds a video: pass {videos[0]})" if len(videos) == 1 else ""
    raise SequenceError(f"{path}: no images and no known dataset layout found{hint}; pass a folder of images")
