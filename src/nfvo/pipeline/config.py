"""The settings of the pipeline, validated once (:class:`TrackConfig`)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from nfvo.choices import DEVICES, INITS, PENALTIES, REFINES, SCALES, SCORES, TRACK_FLOWS, WEIGHTINGS
from nfvo.errors import NfvoError


@dataclass
class TrackConfig:
    """Settings of the pipeline (defaults are the benchmarked ones; see docs/BENCHMARKS.md).

    Attributes:
        flow: normal-flow method (:data:`nfvo.choices.TRACK_FLOWS`); ``auto`` = NFlowNet when its checkpoint is
            shipped, else ``dis-medium``; ``groundtruth`` = from depth and ground-truth poses (an upper bound
            for evaluation only).
        flow_weights: NFlowNet checkpoint (None: shipped).
        init: start of the cheirality layer (:data:`nfvo.choices.INITS`, :mod:`nfvo.pose.init`).
        scale: step lengths (:data:`nfvo.choices.SCALES`): ``window`` (measured against each other through
            patch depths shared over the last ``window`` frames, :mod:`nfvo.pipeline.backend`; the first step is
            PoseNet's where PoseNet is loaded, else 1), ``posenet`` (|V| of PoseNet, pair by pair), ``gt`` (from
            ground truth: evaluation protocol), ``none`` (unit steps).
        window: frames solved together for ``scale=window`` (2 = each new pair against the patches of the pairs
            before it only); poses are written once they leave the window.
        window_rotation: the window refines each pair's rotation with its steps (held near the frontend's);
            off by default: on the suite it helps the rendered footage and costs KITTI's ATE and P000's rotation
            (docs/BENCHMARKS.md), and doubles the window's cost.
        window_direction: the window refines each pair's translation direction with its steps (held near the
            frontend's); off by default: on the suite it makes the per-pair direction worse on KITTI and the
            drives (docs/BENCHMARKS.md). With ``window_rotation`` the window solves each pair's SE(3).
        posenet: load PoseNet for ``init=auto`` (one more start) and ``scale=window`` (its first step sets the
            trajectory's unit, roughly metric where PoseNet is right); ``init=posenet`` and ``scale=posenet``
            load it anyway.
        posenet_weights: PoseNet checkpoint (None: shipped).
        work_width, work_height: flow and pose run on the frames shrunk (area, aspect kept, intrinsics scaled) to
            fit in this box, never enlarged: 640x480 -> 320x240, KITTI's 1241x376 -> 640x194. A height box keeps
            wide frames from being starved of rows (KITTI at 320x97 had 3x the direction error of 640x194).
        max_pixels, keep, score, weighting: pixel selection of the layer
            (:func:`nfvo.pose.sampling.sample_pixels`). With ``score`` or ``weighting`` ``confidence``,
            NFlowNet's own error head is used; an external flow (dis-*, classical) is scored by the learned
            scorer :mod:`nfvo.flow.confidence` (one backward flow and a 44k-parameter U-Net per pair).
        search_directions, search_best: the coarse search grid and how many of its starts the layer refines.
        max_iter: cheirality LM iteration limit. previous_start: the previous pair's solution is one more start
            of the layer. penalty: the layer's penalty (:data:`nfvo.choices.PENALTIES`).
        max_rotation_change: trust region (deg/frame) of the layer's Omega around the reference start's; None
            disables it (:func:`nfvo.pipeline.frontend.select_in_trust_region`).
        refine, refine_keep, refine_pixels: ``patch`` refines the layer's pose with :mod:`nfvo.pose.patchdepth`
            (one positive inverse depth per patch, residuals in expected errors) on its own sample: the best
            ``refine_keep`` of the pixels by ``score``, at most ``refine_pixels``; ``none`` skips it.
        threads: torch's and the BLAS library's threads while the pipeline runs (1 is fastest for the layer's
            small batches and the window's sparse solves).
        prefetch: the next pairs' normal flows (:data:`nfvo.pipeline.stream.PREFETCH_PAIRS`) are computed in
            threads of their own while this pair is solved (the output is the same bytes either way).
        device: ``cpu`` or ``cuda`` (networks only; the layer's small solves stay on the CPU).
    """

    flow: str = "auto"
    flow_weights: str | None = None
    init: str = "auto"
    scale: str = "window"
    window: int = 6
    window_rotation: bool = False
    window_direction: bool = False
    posenet: bool = False
    posenet_weights: str | None = None
    work_width: int = 640
    work_height: int = 240
    max_pixels: int = 4000
    keep: float = 0.5
    score: str = "confidence"
    weighting: str = "uniform"
    search_directions: int = 48
    search_best: int = 2
    max_iter: int = 15
    previous_start: bool = True
    penalty: str = "hinge2"
    refine: str = "patch"
    refine_keep: float = 0.25
    refine_pixels: int = 8000
    max_rotation_change: float | None = 2.0
    threads: int = 1
    prefetch: bool = True
    device: str = "cpu"

    def validate(self) -> None:
        """Raise :class:`~nfvo.errors.NfvoError` for an unknown choice or an out-of-range number."""
        for name, allowed in (("flow", TRACK_FLOWS), ("init", INITS), ("scale", SCALES), ("refine", REFINES),
                              ("score", SCORES), ("weighting", WEIGHTINGS), ("penalty", PENALTIES),
                              ("device", DEVICES)):
            value = getattr(self, name)
            if value not in allowed:
                raise NfvoError(f"unknown `{name}` {value!r}; choose one of {', '.join(allowed)}")
        for name in ("keep", "refine_keep"):
            if not 0 < getattr(self, name) <= 1:
                raise NfvoError(f"`{name}` must be in (0, 1], got {getattr(self, name)}")
        for name, low in (("max_pixels", 1), ("refine_pixels", 1), ("work_width", 1), ("work_height", 1),
                          ("threads", 1), ("window", 2)):
            if getattr(self, name) < low:
                raise NfvoError(f"`{name}` must be at least {low}, got {getattr(self, name)}")

    def fingerprint(self) -> str:
        """Hash of the settings that change the output (a resumed run must use the same)."""
        d = asdict(self)
        for same_bytes in ("device", "prefetch"):
            d.pop(same_bytes)
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]
