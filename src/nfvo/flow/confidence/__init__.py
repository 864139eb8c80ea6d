"""Per-pixel confidence of normal flow for any optical flow: the learned scorer, loaded and applied.

Why: the cheirality constraint breaks down between 0.3 and 0.6 px of normal-flow error, and *which* pixels it
sees matters more than the mean error (DIS-medium's best 50 % by true error gives ~1 deg poses, all of it
~20 deg). NFlowNet has its own error head; the scorer gives the same to an external flow (OpenCV DIS,
classical, Farneback: :func:`nfvo.flow.registry.scorable_methods`).

The parts, one module each: the per-pixel evidence it sees (:mod:`nfvo.flow.confidence.features`), the
network (:mod:`nfvo.flow.confidence.net`, ~44k parameters, predicting log b, the Laplace scale of the error of
n.g in pixels), the calibration of b to the mean absolute normal-flow error in pixels
(:mod:`nfvo.flow.confidence.calibration`), the training (:mod:`nfvo.flow.confidence.train`), and the ranking
metrics that judge it (:mod:`nfvo.metrics.ranking`). ``confidence = 1 / (1 + expected_error)`` as for NFlowNet
(:class:`nfvo.flow.infer.NormalFlow`).

Example::

    scorer = load_confidence()                               # shipped weights/confidence.pt
    nf = NormalFlowEstimator("dis-medium")(gray1, gray2)
    nf = with_confidence(nf, gray1, gray2, scorer)           # nf.confidence, nf.expected_error filled in
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo import checkpoint
from nfvo.errors import ModelError, NfvoError
from nfvo.flow.confidence.calibration import Calibration
from nfvo.flow.confidence.features import FEATURES, flow_features
from nfvo.flow.registry import compute_flow

CHECKPOINT_FORMAT = "nfvo-confidence"
CHECKPOINT_VERSION = 1
DEFAULT_WEIGHTS = checkpoint.shipped("confidence.pt")


@dataclass
class ConfidenceScorer:
    """A loaded scorer: the network, its calibration, and what it was trained on (``meta``)."""

    net: object
    calibration: Calibration
    meta: dict

    def raw_scale(self, gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray, flow_bw: np.ndarray) -> np.ndarray:
        """Uncalibrated Laplace scale b (H, W) float32 px of the error of n.g of ``flow`` (H, W, 2 px), with
        ``flow_bw`` the same method's flow of frame 2 to frame 1 (H, W, 2 px)."""
        import torch

        x = torch.from_numpy(flow_features(gray1, gray2, flow, flow_bw))[None]
        with torch.inference_mode():
            return torch.exp(self.net(x))[0, 0].numpy()

    def __call__(self, gray1: np.ndarray, gray2: np.ndarray, flow: np.ndarray,
                 flow_bw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(expected_error, confidence), each (H, W) float32: calibrated mean |error of n.g| in pixels, and
        ``1 / (1 + expected_error)`` in (0, 1], for frames gray1, gray2 (H, W grey 0-255), their flow and the
        backward flow of the same method (each (H, W, 2) px)."""
        expected = self.calibration(self.raw_scale(gray1, gray2, flow, flow_bw))
        return expected, (1.0 / (1.0 + expected)).astype(np.float32)


def save_confidence(path, net, calibration: Calibration, meta: dict) -> None:
    """Write a scorer checkpoint atomically (format ``nfvo-confidence`` v1; weights stored as float16)."""
    checkpoint.save(path, CHECKPOINT_FORMAT, {
        "width": net.stem.out_channels, "features": list(FEATURES),
        "state_dict": {k: v.half() for k, v in net.state_dict().items()},
        "calibration": dataclasses.asdict(calibration), "meta": meta}, CHECKPOINT_VERSION)


def load_confidence(path=None) -> ConfidenceScorer:
    """Load a scorer checkpoint (default: the shipped ``weights/confidence.pt``).

    Raises:
        ModelError: missing, unreadable, not a confidence checkpoint, or made for other features.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    state = checkpoint.load(path, CHECKPOINT_FORMAT, what="confidence", version=CHECKPOINT_VERSION,
                            hint="train one with `nfvo train confidence`")
    if state.get("features") != list(FEATURES):
        raise ModelError(f"{path}: trained on features {state.get('features')}, this nfvo computes {FEATURES}; "
                         "train it again with `nfvo train confidence`")

    def build():
        from nfvo.flow.confidence.net import make_net

        net = make_net(state["width"])
        net.load_state_dict({k: v.float() for k, v in state["state_dict"].items()})
        return ConfidenceScorer(net.eval(), Calibration(**state["calibration"]), state.get("meta", {}))

    return checkpoint.restore(path, "confidence scorer", build)


def with_confidence(nf, gray1: np.ndarray, gray2: np.ndarray, scorer: ConfidenceScorer, flow_bw=None):
    """A copy of :class:`~nfvo.flow.infer.NormalFlow` ``nf`` (which must carry its optical ``flow``) with
    ``confidence`` and ``expected_error`` (px) from ``scorer``; gray1, gray2 the (H, W) frames it came from.
    ``flow_bw`` (H, W, 2 px), the same method's flow of frame 2 to 1, is computed when not given (with the
    method's shipped weights, if it has any).

    Raises:
        NfvoError: ``nf`` has no optical flow (a method that yields normal flow only).
    """
    if nf.flow is None:
        raise NfvoError(f"normal-flow method {nf.method} yields no optical flow to score")
    if flow_bw is None:
        flow_bw = compute_flow(nf.method, gray2, gray1)
    expected, conf = scorer(gray1, gray2, nf.flow, flow_bw)
    return dataclasses.replace(nf, confidence=conf, expected_error=expected)
