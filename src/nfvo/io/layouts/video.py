"""A video file: OpenCV must open it, report a codec and more than one frame; timestamps are frame index / its
frame rate (``fps`` overrides). A file counts as a video only with a known video extension (or ``layout``
video), since FFmpeg opens almost anything: a text file decodes as rendered text frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nfvo.errors import SequenceError
from nfvo.io.layouts.base import DEFAULT_FPS, Request, Source


def read_video(path: Path, request: Request) -> Source:
    """A video file; its frames are named ``video.mp4#i``."""
    import cv2

    if not path.is_file():
        raise SequenceError(f"{path}: not a video file; check `layout`")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SequenceError(f"{path}: OpenCV cannot open this video; convert it (e.g. ffmpeg -i IN out.mp4)")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    native = cap.get(cv2.CAP_PROP_FPS)
    codec = int(cap.get(cv2.CAP_PROP_FOURCC))
    cap.release()
    if codec <= 0 or count <= 1:
        what = "no video codec" if codec <= 0 else f"{max(count, 0)} frame(s)"
        raise SequenceError(f"{path}: not a video OpenCV can read ({what}); pass a video of more than one frame "
                            "or a folder of images")
    notes = []
    rate = request.fps or (native if native and np.isfinite(native) and native > 0 else None)
    if rate is None:
        rate = DEFAULT_FPS
        notes.append(f"{path}: no frame rate in the video; assuming {rate:g} Hz (pass `fps`)")
    images = [f"{path}#{i}" for i in range(max(count, 0))]
    return Source("video", path, images, np.arange(len(images)) / rate, f"video {rate:g} Hz", notes=notes,
                  calib_missing="no calibration for a video")
