"""Pose files read line by line: rows of numbers, increasing timestamps, unit quaternions, one-line errors.

Every error names the file and the line (``path:12: ...``) and says what was expected there.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from nfvo.errors import TrajectoryError

# |q| within this of 1 is print rounding, normalised silently; up to _QUAT_WARN it is normalised with a
# warning; beyond that (or zero) the line is rejected: it is most likely a wrong column order.
_QUAT_SILENT = 1e-3
_QUAT_WARN = 0.1


def read_text(path: Path) -> str:
    """The file's text (UTF-8, a BOM dropped); TrajectoryError when missing, a folder or not text."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise TrajectoryError(f"{path}: is a directory, expected a trajectory file") from None
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise TrajectoryError(f"{path}: not a text file") from None


def is_comment(line: str) -> bool:
    """Blank lines and lines starting with ``#`` or ``//`` hold no pose."""
    s = line.strip()
    return not s or s.startswith("#") or s.startswith("//")


def read_rows(path: Path, sep: str | None = "auto", text: str | None = None) -> tuple[list[list[str]], list[int]]:
    """Non-comment, non-blank lines split on ``sep`` (None: any whitespace; ``"auto"``: commas when the first
    such line has one, else whitespace), with their 1-based line numbers."""
    text = read_text(path) if text is None else text
    rows, lines = [], []
    for n, line in enumerate(text.splitlines(), start=1):
        if is_comment(line):
            continue
        s = line.strip()
        if sep == "auto":
            sep = "," if "," in s else None
        rows.append([c.strip() for c in s.split(sep)] if sep else s.split())
        lines.append(n)
    if not rows:
        raise TrajectoryError(f"{path}: empty (no pose lines)")
    return rows, lines


def to_matrix(path: Path, rows, lines, ncols: tuple[int, ...], what: str) -> np.ndarray:
    """Float64 matrix of the rows, checking the column count, numbers and finiteness line by line."""
    width = len(rows[0])
    if width not in ncols:
        raise TrajectoryError(
            f"{path}:{lines[0]}: {width} columns, a {what} line has {' or '.join(map(str, ncols))}"
        )
    for row, n in zip(rows, lines, strict=True):
        if len(row) != width:
            raise TrajectoryError(f"{path}:{n}: {len(row)} columns where the file's first line has {width}")
    try:
        mat = np.fromiter(map(float, itertools.chain.from_iterable(rows)), np.float64).reshape(
            len(rows), width
        )
    except ValueError:
        for row, n in zip(rows, lines, strict=True):
            for tok in row:
                try:
                    float(tok)
                except ValueError:
                    raise TrajectoryError(f"{path}:{n}: not a number: {tok!r}") from None
        raise
    bad = ~np.isfinite(mat).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise TrajectoryError(f"{path}:{lines[i]}: NaN or infinite value")
    return mat


def check_increasing(path: Path, t: np.ndarray, lines, what: str = "timestamp", strict: bool = True) -> None:
    """Raise at the first value of ``t`` (N,) (seconds, or frame indices) not after (``strict``) / before the
    previous one, naming its line."""
    d = np.diff(t)
    bad = d <= 0 if strict else d < 0
    if bad.any():
        i = int(np.argmax(bad)) + 1
        raise TrajectoryError(
            f"{path}:{lines[i]}: {what} {t[i]:.6f} is {'not after' if strict else 'before'} the previous one "
            f"({t[i - 1]:.6f}); sort the file by time"
        )


def drop_repeats(path: Path, t: np.ndarray, lines, warn) -> np.ndarray:
    """Rows to keep: of poses sharing a timestamp only the last (evo's matching also picks the last);
    a decreasing timestamp is an error."""
    check_increasing(path, t, lines, strict=False)
    d = np.diff(t)
    keep = np.ones(len(t), dtype=bool)
    keep[:-1] = d != 0
    if not keep.all() and warn is not None:
        i = int(np.argmin(keep))
        warn(
            f"{path}: {int((~keep).sum())} pose(s) repeat the timestamp of the next line (first at line "
            f"{lines[i]}); kept the later one"
        )
    return keep


def unit_quaternions(path: Path, q_xyzw: np.ndarray, lines, warn, order: str = "qx qy qz qw") -> np.ndarray:
    """Unit quaternions (N, 4) scalar-last: zero or far-from-unit ones are errors, near-unit ones normalised.
    ``order``: the columns as the file holds them, for the error message."""
    norm = np.linalg.norm(q_xyzw, axis=1)
    dev = np.abs(norm - 1.0)
    far = dev > _QUAT_WARN
    if far.any():
        i = int(np.argmax(far))
        kind = "zero" if norm[i] < 1e-12 else f"non-unit (norm {norm[i]:.6g})"
        raise TrajectoryError(
            f"{path}:{lines[i]}: {kind} quaternion; expected {order} of norm 1 (check the column order)"
        )
    loud = dev > _QUAT_SILENT
    if loud.any() and warn is not None:
        i = int(np.argmax(dev))
        warn(
            f"{path}: {int(loud.sum())} quaternion(s) not of unit norm (worst {norm[i]:.6g} at line "
            f"{lines[i]}); normalised"
        )
    return q_xyzw / norm[:, None]
