"""One way to save and load the checkpoints of nfvo's models (NFlowNet, PoseNet, the confidence scorer).

A checkpoint is a dict of plain Python values and tensors tagged with its model's ``format`` name and a
``version``. :func:`save` writes it atomically (a temporary file beside the target, renamed on success, so an
interrupted run never leaves half a file); :func:`load` reads it with ``torch.load(weights_only=True)``, which
refuses pickled code, and turns every way a file can be wrong (missing, not a torch file, another model's
file, a newer version, weights that do not fit the network) into a one-line :class:`~nfvo.errors.ModelError`
naming the file and what to do. torch is imported only when a file is written or read.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from nfvo.errors import ModelError

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# where a file's format name is stored: PoseNet checkpoints written before this module (the shipped one among
# them) carry it as "kind"
_TAG_KEYS = ("format", "kind")


def shipped(name: str) -> Path:
    """Path of the checkpoint file ``name`` (e.g. ``"nflownet.pt"``) shipped inside the package."""
    return WEIGHTS_DIR / name


def save(path, fmt: str, payload: dict, version: int = 1) -> None:
    """Write ``payload`` (tensors and plain Python values only) tagged with ``fmt`` and ``version`` to ``path``,
    atomically."""
    import torch

    from nfvo.io.files import atomic_path

    with atomic_path(path) as tmp:
        torch.save({"format": fmt, "version": version, **payload}, tmp)


def load(path, fmt: str, *, what: str, hint: str, version: int = 1) -> dict:
    """The checkpoint dict in ``path``, checked to be of format ``fmt`` and at most ``version``.

    Args:
        what: the model's name in messages (``"NFlowNet"``).
        hint: what the user can do about a bad file, e.g. ``"check `weights`"``.
    Raises:
        ModelError: the file is missing, unreadable, of another format or newer than this nfvo reads.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no {what} checkpoint there; {hint}")
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a corrupt or unsafe file
        raise ModelError(f"{path}: not a readable {what} checkpoint ({type(exc).__name__}); {hint}") from exc
    tag = next((state[k] for k in _TAG_KEYS if k in state), None) if isinstance(state, dict) else None
    if tag != fmt:
        found = f"format {tag!r}" if isinstance(tag, str) else "no nfvo format tag"
        raise ModelError(f"{path}: wrong kind of weights file ({found}), not a {what} checkpoint; {hint}")
    if not isinstance(state.get("version", 1), int) or state.get("version", 1) > version:
        raise ModelError(f"{path}: {what} checkpoint version {state.get('version')!r} is newer than this nfvo "
                         "reads; update nfvo")
    return state


def restore(path, what: str, build: Callable):
    """``build()``, the network made from a loaded checkpoint, with a ModelError naming ``path`` when the
    stored weights do not fit the architecture (missing keys, wrong shapes, unknown settings)."""
    try:
        return build()
    except (TypeError, KeyError, ValueError, RuntimeError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ModelError(f"{path}: checkpoint does not match the {what} architecture ({message})") from exc
