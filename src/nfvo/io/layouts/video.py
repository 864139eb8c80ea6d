"""Any video file OpenCV opens; timestamps are frame index / its frame rate (``fps`` overrides)."""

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
    cap.release()
    notes = []
    rate = request.fps or (native if native and np.isfinite(native) and native > 0 else None)
    if rate is None:
        rate = DEFAULT_FPS
        notes.append(f"{path}: no frame rate in the video; assuming {rate:g} Hz (pass `fps`)")
    images = [f"{path}#{i}" for i in range(max(count, 0))]
    return Source("video", path, images, np.arange(len(images)) / rate, f"video {rate:g} Hz", notes=notes,
                  calib_missing="no calibration for a video")
