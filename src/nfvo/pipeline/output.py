"""The files of a streamed run: the trajectory written line by line to ``OUT.partial``, a resume checkpoint in
``OUT.partial.state.json``, and a lock ``OUT.lock`` that keeps a second run off the same output.

At the end ``OUT.partial`` is renamed to ``OUT``. The lock holds the owner's process id; a lock whose process
is gone (a killed run) is taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from pathlib import Path

import numpy as np

from nfvo.errors import InputError
from nfvo.io.files import atomic_write, ensure_folder
from nfvo.io.trajectory import TUM_HEADER, format_poses


def pose_line(fmt: str, timestamp: float, T_wc: np.ndarray) -> str:
    """One trajectory line of pose T_wc (4, 4, camera-to-world, metres) at ``timestamp`` (s), as
    :func:`nfvo.io.trajectory.format_poses` writes it (``tum`` or ``kitti``)."""
    return format_poses(fmt, [timestamp], np.asarray(T_wc)[None])


def header(fmt: str) -> str:
    """The first line(s) of a trajectory file of ``fmt``."""
    return TUM_HEADER if fmt == "tum" else ""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


class RunFiles:
    """The partial trajectory, the checkpoint and the lock of one output path."""

    def __init__(self, out: str | os.PathLike):
        self.out = Path(out)
        self.partial = self.out.with_name(self.out.name + ".partial")
        self.state_path = self.out.with_name(self.out.name + ".partial.state.json")
        self.lock_path = self.out.with_name(self.out.name + ".lock")

    @contextlib.contextmanager
    def locked(self):
        """Hold ``OUT.lock`` for the duration; refuse while another live process holds it."""
        ensure_folder(self.out.parent)
        me = f"{os.getpid()} {socket.gethostname()}"
        for _ in range(2):
            try:
                fd = os.open(self.lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and owner[1] == socket.gethostname() and not _alive(owner[0]):
                    with contextlib.suppress(FileNotFoundError):
                        self.lock_path.unlink()  # a killed run's lock: take it over
                    continue
                who = f"process {owner[0]} on {owner[1]}" if owner else "another run"
                raise InputError(f"{self.out}: {who} is writing this output ({self.lock_path.name}); wait for it "
                                 "to finish or choose another output path") from None
            except OSError as exc:
                raise InputError(f"{self.out.parent}: cannot write here ({exc.strerror}); choose another output "
                                 "path") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(me)
            break
        try:
            yield self
        finally:
            with contextlib.suppress(FileNotFoundError):
                if self.lock_path.read_text() == me:
                    self.lock_path.unlink()

    def _owner(self) -> tuple[int, str] | None:
        try:
            pid, host = self.lock_path.read_text().split(maxsplit=1)
            return int(pid), host.strip()
        except (OSError, ValueError):
            return None

    def read_checkpoint(self, fingerprint: str, n_frames: int) -> tuple[dict | None, bool]:
        """(checkpoint or None, complete) of an earlier run, for a resume."""
        if self.state_path.is_file() and self.partial.is_file():
            try:
                state = json.loads(self.state_path.read_text())
            except (OSError, ValueError):
                raise InputError(f"{self.state_path}: unreadable resume state; delete it and {self.partial} to "
                                 "start over") from None
            if state.get("fingerprint") != fingerprint:
                raise InputError(f"{self.partial}: written with other settings; rerun with the same settings or "
                                 "start over without `resume`")
            return state, False
        if self.out.is_file():
            lines = [ln for ln in self.out.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
            if len(lines) == n_frames:
                return None, True
            raise InputError(f"{self.out}: exists with {len(lines)} of {n_frames} poses and no resume state "
                             f"({self.state_path.name}); start over without `resume`")
        return None, False

    def open_partial(self, fmt: str, checkpoint: dict | None):
        """The partial trajectory for appending: fresh (with its header), or cut back to the checkpoint's poses."""
        if checkpoint is None:
            fh = open(self.partial, "w")
            fh.write(header(fmt))
            return fh
        keep = int(checkpoint["done"]) + header(fmt).count("\n")
        lines = self.partial.read_text().splitlines(keepends=True)
        self.partial.write_text("".join(lines[:keep]))  # drop lines written after the last checkpoint
        return open(self.partial, "a")

    def write_checkpoint(self, state: dict) -> None:
        with atomic_write(self.state_path) as fh:
            fh.write(json.dumps(state))

    def finish(self, record: dict | None = None) -> None:
        """The partial trajectory becomes OUT, after its frame ``record`` (:mod:`nfvo.io.sidecar`) is written
        beside it, or an earlier run's record is removed; the checkpoint goes."""
        from nfvo.io.sidecar import read_record, sidecar_path

        if record is not None:
            with atomic_write(sidecar_path(self.out)) as fh:
                fh.write(json.dumps(record))
        else:
            with contextlib.suppress(InputError):  # an unreadable file of that name is not ours: left alone
                if read_record(self.out) is not None:  # a KITTI run's record would misdescribe these rows
                    sidecar_path(self.out).unlink()
        os.replace(self.partial, self.out)
        with contextlib.suppress(FileNotFoundError):
            self.state_path.unlink()

    def discard(self) -> None:
        """Remove the partial trajectory and the checkpoint (bad input: nothing to resume)."""
        for p in (self.partial, self.state_path):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
