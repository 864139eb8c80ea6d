"""Image files read without decoder noise: header sizes, and decoding that checks the file is whole first.

OpenCV's PNG and JPEG decoders print their own lines on stderr for a truncated or corrupt file (libpng's
``Read Error``, libjpeg's ``Premature end of JPEG file``), and a truncated JPEG even decodes to a partly grey
image. The checks here find those files from their structure (PNG chunk lengths and CRCs up to ``IEND``, the
JPEG end-of-image marker) before any decoder sees them, so the caller's one-line message is all the user reads.
"""

from __future__ import annotations

import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF)


def header_size(path: str) -> tuple[int, int] | None:
    """(width, height) in pixels from a PNG or JPEG header without decoding, or None if not recognised."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    if head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(head):
            if head[i] != 0xFF:
                return None
            marker = head[i + 1]
            seg = int.from_bytes(head[i + 2 : i + 4], "big")
            if marker in _JPEG_SOF:
                return int.from_bytes(head[i + 7 : i + 9], "big"), int.from_bytes(head[i + 5 : i + 7], "big")
            i += 2 + seg
    return None


# the first bytes of each image format, by extension (a frame whose bytes are another file's is found unread)
_MAGIC = {".png": (PNG_SIGNATURE,), ".jpg": (b"\xff\xd8\xff",), ".jpeg": (b"\xff\xd8\xff",), ".bmp": (b"BM",),
          ".tif": (b"II*\x00", b"MM\x00*"), ".tiff": (b"II*\x00", b"MM\x00*"), ".webp": (b"RIFF",),
          ".ppm": (b"P6", b"P3"), ".pgm": (b"P5", b"P2")}


def check_header(path: str) -> tuple[tuple[int, int] | None, str | None]:
    """(width, height) from the header (None when the format has no size parser here) and why the file's first
    bytes are not an image of its extension (None when they are): the cheap check of every frame, no decoding."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except FileNotFoundError:
        return None, "file is missing"
    except OSError as exc:
        return None, f"cannot read the file ({exc.strerror})"
    if not head:
        return None, "empty file"
    suffix = path[path.rfind("."):].lower() if "." in path else ""
    magic = _MAGIC.get(suffix)
    if magic is not None and not any(head.startswith(m) for m in magic):
        return None, f"not a {suffix[1:].upper()} image (its first bytes are {head[:8]!r})"
    return header_size(path), None


def _png_problem(data: bytes) -> str | None:
    """Why a PNG file is broken (a chunk cut short or failing its CRC, no IHDR first, no IEND), or None."""
    if len(data) >= 16 and data[12:16] != b"IHDR":
        return "not a PNG image (no IHDR header)"
    view = memoryview(data)  # the CRC reads each chunk in place: no copy of the file per frame
    pos = 8
    while pos + 12 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > len(data):
            return "truncated PNG file"
        if zlib.crc32(view[pos + 4 : end - 4]) != int.from_bytes(data[end - 4 : end], "big"):
            return f"corrupt PNG file (CRC error in its {kind.decode('latin-1')!r} chunk)"
        if kind == b"IEND":
            return None
        pos = end
    return "truncated PNG file"


def problem(data: bytes) -> str | None:
    """Why the bytes of a PNG or JPEG file cannot be decoded whole, or None (other formats: None)."""
    if data[:8] == PNG_SIGNATURE:
        return _png_problem(data)
    if data[:2] == b"\xff\xd8" and data.rstrip(b"\x00\r\n ")[-2:] != b"\xff\xd9":
        return "truncated JPEG file (no end-of-image marker)"
    return None


def read_image(path: str, flags: int | None = None) -> tuple[np.ndarray | None, str]:
    """Decode an image file: (array as ``cv2.imread`` gives it, "") or (None, why it cannot be read).

    Args:
        path: the image file.
        flags: ``cv2.IMREAD_*`` flags; default ``IMREAD_UNCHANGED`` (16-bit depth PNGs stay 16-bit).
    """
    import cv2

    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        return None, "file is missing"
    except OSError as exc:
        return None, f"cannot read the file ({exc.strerror})"
    why = problem(data) if data else "empty file"
    if why is not None:
        return None, f"cannot decode image ({why})"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
    if img is None or img.size == 0:
        return None, "cannot decode image"
    return img, ""
