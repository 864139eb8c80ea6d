"""Atomic output: write to a temporary file (or folder) beside the target, rename on success, remove on failure.

Outputs get the permissions a plain ``open()`` / ``mkdir()`` would give them (0666 / 0777 masked by the umask,
or the mode of the file they replace), not the 0600 / 0700 of ``tempfile``'s private temporary files. A target
that cannot be written (a read-only or missing parent, a parent that is a file) raises :class:`InputError`
naming the path, before anything is written.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from pathlib import Path

from nfvo.errors import InputError


def _umask() -> int:
    """The process umask, read without changing it where the system says it (Linux), else by setting it back."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _unwritable(path: Path, exc: OSError) -> InputError:
    reason = exc.strerror or type(exc).__name__
    return InputError(f"{path}: cannot write there ({reason}); choose a writable location or fix its permissions")


def ensure_folder(path: str | os.PathLike) -> Path:
    """Create ``path`` and its parents if needed (mode 0777 masked by the umask, as ``mkdir`` does).

    Raises:
        InputError: when it cannot be created (a parent is a file, is read-only, ...).
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _unwritable(path, exc) from None
    return path


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _unwritable(path, exc) from None


def _file_mode(path: Path) -> int:
    """The mode a plain ``open(path, "w")`` leaves: the existing file's, else 0666 masked by the umask."""
    with contextlib.suppress(FileNotFoundError):
        return stat.S_IMODE(path.stat().st_mode)
    return 0o666 & ~_umask()


def _temporary_file(path: Path, prefix: str, suffix: str) -> tuple[int, Path]:
    _make_parent(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
        os.fchmod(fd, _file_mode(path))
    except OSError as exc:
        raise _unwritable(path, exc) from None
    return fd, Path(tmp)


def _replace(tmp: Path, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as exc:
        raise _unwritable(path, exc) from None


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w"):
    """Open a temporary file beside ``path`` for writing; on success it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left as it was.

    Raises:
        InputError: when ``path`` cannot be written (checked before the caller writes anything).
    """
    path = Path(path)
    fd, tmp = _temporary_file(path, f".{path.name}.", ".tmp")
    try:
        handle = os.fdopen(fd, mode)
        try:
            yield handle
        finally:
            handle.close()
        _replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path`` for a writer that wants a file name (cv2, matplotlib, numpy).

    Raises:
        InputError: when ``path`` cannot be written (checked before the caller writes anything).
    """
    path = Path(path)
    fd, tmp = _temporary_file(path, f".{path.stem}.", path.suffix)
    os.close(fd)
    try:
        yield tmp
        _replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def refuse_non_empty(path: str | os.PathLike, force: bool) -> None:
    """Raise InputError when ``path`` exists and is a file or a non-empty folder, unless ``force``."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())) and not force:
        raise InputError(f"{path} exists and is not empty; choose another folder or pass `force`")


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, force: bool = False):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` (and whatever it held).

    An existing non-empty ``path`` is refused unless ``force``; on an exception the temporary folder is removed
    and ``path`` is left as it was. The folder gets ``mkdir``'s mode (0777 masked by the umask).

    Raises:
        InputError: ``path`` is not empty (without ``force``) or cannot be written.
    """
    path = Path(path)
    refuse_non_empty(path, force)
    _make_parent(path)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_umask())
    except OSError as exc:
        raise _unwritable(path, exc) from None
    try:
        yield tmp
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
        _replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
