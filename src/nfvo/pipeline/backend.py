"""Poses from the frontend's pairs: the scale policy, how each pair's step length is decided and when a pose is
final.

:class:`ChainBackend` chains every pair with its own step length (``scale`` = ``posenet``, ``gt`` or ``none``)
and hands each pose out at once. :class:`WindowBackend` (``scale=window``) measures the step lengths of the
last ``window`` frames against each other through shared patch depths (:mod:`nfvo.pose.steps`) and hands a
pose out once its pair leaves the window. Where to change the window: :class:`WindowBackend` and its
constants; which backend a setting gets: :func:`make_backend`; the step a pair starts with (PoseNet's, the
ground truth's or 1): :func:`step_length`.
"""

from __future__ import annotations

import numpy as np

from nfvo.geometry.lie import inverse
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.pair import FramePose
from nfvo.pipeline.window import WindowBackend


def chain(T_rels, T0: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world poses (N+1, 4, 4) from N relative poses ``T_wc(i)^-1 T_wc(i+1)``, starting at T0 (identity)."""
    poses = [np.eye(4) if T0 is None else np.asarray(T0, np.float64)]
    for T in T_rels:
        poses.append(poses[-1] @ T)
    return np.stack(poses)


def step_length(scale: str, f0, f1, prior, prev) -> float:
    """Metres per frame of a pair: PoseNet's |V| (``posenet``; for ``window`` and ``direct`` the prior they start
    from, which sets the trajectory's unit), the ground truth's (``gt``; the previous step, else 1, where a frame
    has none), or 1 (``none``, and ``window`` / ``direct`` without PoseNet). f0, f1: the pair's frames; prior: PoseNet's (V, Omega) or
    None; prev: the previous pair's (t, Omega) or None."""
    if scale == "gt":
        if f0.gt_pose is None or f1.gt_pose is None:
            step = 0.0 if prev is None else float(np.linalg.norm(prev[0]))
            return step if step > 0 else 1.0
        return float(np.linalg.norm((inverse(f0.gt_pose) @ f1.gt_pose)[:3, 3]))
    if scale in ("posenet", "window", "direct") and prior is not None:
        return float(np.linalg.norm(prior[0]))
    return 1.0


class ChainBackend:
    """Each pair with the frontend's own step length, chained at once (no lag)."""

    lag = 0  # pairs a pose waits for before it is final

    def __init__(self):
        self.T = np.eye(4)

    def start(self, index: int, timestamp: float) -> FramePose:
        """The first frame's pose (identity)."""
        self.T = np.eye(4)
        return FramePose(index, timestamp, self.T.copy())

    def push(self, pair, evidence=None) -> list[FramePose]:
        """The poses made final by one more pair (here: the pair's end frame). evidence: the frontend's
        :class:`~nfvo.pipeline.frontend.Evidence` of the pair (its flow, pixels and frames)."""
        self.T = self.T @ pair.T_rel
        return [FramePose(pair.index1, pair.t1, self.T.copy(), pair)]

    def flush(self) -> list[FramePose]:
        """The poses still held at the end of the sequence."""
        return []

    def state(self) -> dict:
        return {"T": self.T.tolist()}

    def restore(self, state: dict) -> None:
        self.T = np.array(state["T"], np.float64)


def make_backend(config: TrackConfig, camera, work_camera):
    """The backend for ``config.scale`` (``camera``: the input frames', ``work_camera``: the frontend's working
    size): the window for ``window``, the direct window for ``direct``, else per-pair chaining."""
    if config.scale == "window":
        return WindowBackend(config, work_camera)
    if config.scale == "direct":
        from nfvo.pipeline.direct import DirectBackend  # imports the direct solver only where it is used

        return DirectBackend(config, camera, work_camera)
    return ChainBackend()
