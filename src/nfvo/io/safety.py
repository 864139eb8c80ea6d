"""Outputs that must not replace an input: checked before any work, so a run never destroys what it reads.

An output is refused when it is one of the input files (a frame, the ground truth, a calibration or times
file, a trajectory being scored), lies inside a folder the layout reads frames or depth maps from (a new file
there would become a frame), or, for a folder output, holds any of them. ``force`` lets a file output through;
a folder output that would swallow an input is refused even then, because replacing it deletes the input.
Outputs must also differ from each other, and their folders must be writable.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from nfvo.errors import InputError

# files a layout reads beside its frames (calibration, timestamps, ground truth, synth metadata)
LAYOUT_FILES = ("calib.txt", "times.txt", "rgb.txt", "depth.txt", "groundtruth.txt", "accelerometer.txt",
                "pose_left.txt", "pose_right.txt", "nfvo_synth.json", "sensor.yaml", "data.csv")


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


@dataclass
class Inputs:
    """What a command reads: files (resolved path -> what it is, in words) and folders of frames."""

    files: dict[Path, str] = field(default_factory=dict)
    folders: dict[Path, str] = field(default_factory=dict)

    def add_file(self, path, what: str) -> None:
        if path is not None:
            self.files.setdefault(_real(path), what)

    def add_folder(self, path, what: str) -> None:
        if path is not None:
            self.folders.setdefault(_real(path), what)

    def _identities(self) -> dict[tuple[int, int], str]:
        """(device, inode) of the existing input files: an output reached through a hard link is one too."""
        ids = {}
        for path, what in self.files.items():
            try:
                st = path.stat()
            except OSError:
                continue
            ids[(st.st_dev, st.st_ino)] = what
        return ids

    def hit(self, out: Path) -> str | None:
        """What the output file ``out`` would do to an input, in words (``replace the ground truth``), or None."""
        real = _real(out)
        if real in self.files:
            return f"replace {self.files[real]}"
        for folder, what in self.folders.items():
            if _inside(real, folder):
                return f"land inside {what} ({folder}), where the sequence reads its frames"
        if out.exists():
            st = out.stat()
            what = self._identities().get((st.st_dev, st.st_ino))
            return None if what is None else f"replace {what} (a hard link to it)"
        return None

    def swallowed(self, out_dir: Path) -> str | None:
        """How a folder output ``out_dir`` overlaps an input (``hold the ground truth (path)``), or None."""
        real = _real(out_dir)
        for path, what in (*self.folders.items(), *self.files.items()):
            if _inside(path, real):
                return f"hold {what} ({path}), and replacing it would delete the input"
            if _inside(real, path):
                return f"lie inside {what} ({path})"
        return None


def sequence_inputs(seq) -> Inputs:
    """The inputs of a :class:`~nfvo.io.sequences.Sequence`: its frames' and depth maps' folders, the layout's
    files beside them, the ground-truth file (the layout's own too, for KITTI), or the video file."""
    inputs = Inputs()
    root = Path(seq.path)
    inputs.add_file(seq.gt_path, "the ground truth")
    if seq.layout == "video":
        inputs.add_file(root, "the video")
        return inputs
    image_dirs = {Path(p).parent for p in seq.image_paths}
    depth_dirs = {Path(p).parent for p in seq.depth_paths if p}
    for d in image_dirs:
        inputs.add_folder(d, "the sequence's image folder")
    for d in depth_dirs:
        inputs.add_folder(d, "the sequence's depth folder")
    for d in {root, *image_dirs, *(d.parent for d in image_dirs), *depth_dirs}:
        for name in LAYOUT_FILES:
            if (d / name).is_file():
                inputs.add_file(d / name, f"the sequence's {name}")
    if seq.layout == "kitti":
        for poses in (root.parent / "poses", root.parent.parent / "poses"):
            inputs.add_file(poses / f"{root.name}.txt", "the sequence's ground truth")
    return inputs


def _check_writable(out: Path, name: str) -> None:
    """Refuse an output whose nearest existing ancestor is not a writable folder (checked, nothing created)."""
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{out}: cannot write there (`{name}`: {parent} is a file); choose a writable location")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{out}: cannot write there (`{name}`: {parent} is not writable); choose a writable "
                         "location or fix its permissions")


def check_outputs(outputs: dict[str, str | os.PathLike | None], inputs: Inputs, force: bool = False, *,
                  folders: tuple[str, ...] = ()) -> None:
    """Refuse outputs that would replace an input, that coincide, or that cannot be written.

    Args:
        outputs: the command's output paths by the parameter that names them (``out``, ``plot`` ...); None
            entries are skipped.
        inputs: what the command reads (:func:`sequence_inputs`, or :class:`Inputs` built by the caller).
        force: let a file output replace an input file anyway.
        folders: the names in ``outputs`` that are folders (a folder holding an input is refused always).
    Raises:
        InputError: one line naming the output, what it would replace and what to do.
    """
    seen: dict[Path, str] = {}
    for name, path in outputs.items():
        if path is None:
            continue
        out = Path(path)
        real = _real(out)
        if real in seen:
            raise InputError(f"{out}: given as both `{seen[real]}` and `{name}`; choose two different paths")
        seen[real] = name
        if name in folders:
            what = inputs.swallowed(out)
            if what is not None:
                raise InputError(f"{out}: the `{name}` folder would {what}; choose a folder outside the input")
        else:
            if out.is_dir():
                raise InputError(f"{out}: `{name}` is a folder; name a file")
            what = inputs.hit(out)
            if what is not None and not force:
                raise InputError(f"{out}: `{name}` would {what}; choose another path (or pass `force` to write "
                                 "it anyway)")
        _check_writable(out, name)
