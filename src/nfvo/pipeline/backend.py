"""Poses from the frontend's pairs: how each pair's step length is decided and when a pose is final.

:class:`ChainBackend` chains every pair with its own step length (``scale`` = ``posenet``, ``gt`` or ``none``)
and hands each pose out at once. :class:`WindowBackend` (``scale=window``) measures the step lengths of the
last ``window`` frames against each other through shared patch depths (:mod:`nfvo.pose.steps`) and hands a
pose out once its pair leaves the window. Where to change the window: :class:`WindowBackend` and its
constants; which backend a setting gets: :func:`make_backend`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nfvo.pipeline.config import TrackConfig


@dataclass(frozen=True)
class FramePose:
    """A final pose of one frame.

    Attributes:
        index: the frame's position in the sequence; timestamp: seconds.
        T_wc: (4, 4) camera-to-world pose, trajectory units (metres where the scale is metric), camera axes x
            right, y down, z forward; the first frame is the identity.
        pair: the frontend's PairResult of the pair that ends at this frame, with the step length and T_rel
            the trajectory used (None for the first frame).
        window: the backend's diagnostics of the pair (empty for per-pair step lengths).
    """

    index: int
    timestamp: float
    T_wc: np.ndarray
    pair: object | None = None
    window: dict = field(default_factory=dict)


def chain(T_rels, T0: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world poses (N+1, 4, 4) from N relative poses ``T_wc(i)^-1 T_wc(i+1)``, starting at T0 (identity)."""
    poses = [np.eye(4) if T0 is None else np.asarray(T0, np.float64)]
    for T in T_rels:
        poses.append(poses[-1] @ T)
    return np.stack(poses)


class ChainBackend:
    """Each pair with the frontend's own step length, chained at once (no lag)."""

    lag = 0  # pairs a pose waits for before it is final

    def __init__(self):
        self.T = np.eye(4)

    def start(self, index: int, timestamp: float) -> FramePose:
        """The first frame's pose (identity)."""
        self.T = np.eye(4)
        return FramePose(index, timestamp, self.T.copy())

    def push(self, pair, nf, sample=None) -> list[FramePose]:
        """The poses made final by one more pair (here: the pair's end frame). nf: the pair's NormalFlow;
        sample: the frontend's refinement pixels of the pair (:func:`nfvo.pipeline.frontend.refine_sample`)."""
        self.T = self.T @ pair.T_rel
        return [FramePose(pair.index1, pair.t1, self.T.copy(), pair)]

    def flush(self) -> list[FramePose]:
        """The poses still held at the end of the sequence."""
        return []

    def state(self) -> dict:
        return {"T": self.T.tolist()}

    def restore(self, state: dict) -> None:
        self.T = np.array(state["T"], np.float64)


def make_backend(config: TrackConfig, work_camera):
    """The backend for ``config.scale``: the window for ``window``, else per-pair chaining."""
    if config.scale == "window":
        from nfvo.pipeline.window import WindowBackend

        return WindowBackend(config, work_camera)
    return ChainBackend()
