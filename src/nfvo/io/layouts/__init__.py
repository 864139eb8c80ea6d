"""Dataset layouts: one reader per on-disk layout, behind the dispatch table :data:`READERS`.

A reader is ``read_<name>(root: Path, request: Request) -> Source``: it lists the frames (image paths in time
order) and their timestamps, and finds what the layout itself says about the camera (intrinsics, distortion,
size), depth maps and ground truth. It decodes no image. ``nfvo.io.sequences.open_sequence`` then selects
frames, resolves the camera (undistortion, the user's overrides, resizing) and associates the ground truth, the
same way for every layout. :func:`detect_layout` tells the layout of a path from the files in it.

Adding a layout ``foo``:

1. append ``"foo"`` to ``LAYOUTS`` in :mod:`nfvo.choices` (the command line offers it from there);
2. write ``nfvo/io/layouts/foo.py`` with ``read_foo(root, request) -> Source``: raise
   :class:`~nfvo.errors.SequenceError` when ``root`` is not a ``foo`` sequence (name the library parameter that
   fixes it in backticks, e.g. ```layout```), put non-fatal remarks in ``Source.notes``, read ground truth
   only when ``request.own_gt``, and say in ``Source.calib_missing`` why ``K`` is None when it is;
3. add it to :data:`READERS` below, and teach :func:`detect_layout` (``detect.py``) the files that give it
   away, before the plain-folder fallback;
4. test it in ``tests/test_io_sequences.py`` against a small real or hand-written example.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from nfvo.io.layouts.base import Request, Source
from nfvo.io.layouts.detect import detect_layout
from nfvo.io.layouts.euroc import read_euroc
from nfvo.io.layouts.folder import read_folder
from nfvo.io.layouts.kitti import read_kitti
from nfvo.io.layouts.tartanair import read_tartanair
from nfvo.io.layouts.tum import read_tum
from nfvo.io.layouts.video import read_video

READERS: dict[str, Callable[[Path, Request], Source]] = {
    "kitti": read_kitti,
    "tum": read_tum,
    "tartanair": read_tartanair,
    "euroc": read_euroc,
    "folder": read_folder,
    "video": read_video,
}

__all__ = ["READERS", "Request", "Source", "detect_layout"]
