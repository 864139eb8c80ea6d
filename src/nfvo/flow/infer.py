"""Frame pair -> dense normal flow, by any method: the one entry point the pose stage and the CLI call.

Example::

    est = NormalFlowEstimator("nflownet")          # loads the shipped checkpoint once
    nf = est(frame_i.gray, frame_j.gray)           # NormalFlow: n, g, grad_mag, mask, confidence
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nfvo.choices import FLOW_METHODS as METHODS
from nfvo.errors import NfvoError
from nfvo.geometry.warp import gradient_direction, image_gradient, project_on_gradient

DEFAULT_MIN_GRADIENT = 4.0  # grey levels / px below which the gradient direction is noise


@dataclass
class NormalFlow:
    """Dense normal flow of frame i -> i+1 at the input resolution.

    Attributes:
        n: (H, W, 2) float32 normal-flow vectors, pixels, along g; zero where ``mask`` is False.
        g: (H, W, 2) float32 unit gradient direction of frame i (EVALUATION.md gradient).
        grad_mag: (H, W) float32 |grad I| of frame i, grey levels per pixel.
        mask: (H, W) bool, where the normal flow is defined (|grad I| >= min_gradient).
        confidence: (H, W) float32 in (0, 1], higher = more reliable, ``1 / (1 + expected_error)``; None for
            methods without an error model.
        expected_error: (H, W) float32 predicted mean absolute error of n.g in pixels (the Laplace scale b
            of NFlowNet's error head), or None.
        method: the method that produced it.
        flow: (H, W, 2) float32 the optical flow it was projected from (pixels), or None.
    """

    n: np.ndarray
    g: np.ndarray
    grad_mag: np.ndarray
    mask: np.ndarray
    confidence: np.ndarray | None
    expected_error: np.ndarray | None
    method: str
    flow: np.ndarray | None = None

    @property
    def magnitude(self) -> np.ndarray:
        """(H, W) float32 signed normal-flow magnitude n.g in pixels (the cheirality layer's n_x)."""
        return (self.n * self.g).sum(-1)


class NormalFlowEstimator:
    """A reusable normal-flow estimator (holds the network and its weights).

    Args:
        method: one of ``METHODS``.
        weights: NFlowNet checkpoint path (default: the shipped one); only for ``nflownet``.
        min_gradient: |grad I| (grey levels / px) below which the mask is False and n = 0.
    Raises:
        NfvoError for an unknown method; ModelError for an unreadable checkpoint.
    """

    def __init__(self, method: str = "nflownet", weights=None, min_gradient: float = DEFAULT_MIN_GRADIENT):
        if method not in METHODS:
            raise NfvoError(f"unknown normal-flow method {method!r}; choose one of {', '.join(METHODS)}")
        if weights is not None and method != "nflownet":
            raise NfvoError("--weights applies to --method nflownet only")
        self.method = method
        self.min_gradient = float(min_gradient)
        self.model = None
        self.meta: dict = {}
        if method == "nflownet":
            from nfvo.flow.nflownet import load_nflownet

            self.model, self.meta = load_nflownet(weights)

    def __call__(self, gray1: np.ndarray, gray2: np.ndarray) -> NormalFlow:
        """Normal flow of frame 1 -> frame 2; gray1, gray2 (H, W) float grey levels 0-255, same size."""
        gray1 = np.asarray(gray1, np.float32)
        gray2 = np.asarray(gray2, np.float32)
        if gray1.shape != gray2.shape or gray1.ndim != 2:
            raise NfvoError(f"frames must be two grey images of one size, got {gray1.shape} and {gray2.shape}")
        grad = image_gradient(gray1)
        g, mag = gradient_direction(grad)
        expected = None
        if self.method == "nflownet":
            flow, expected = nflownet_flow(self.model, gray1, gray2)
        elif self.method == "classical":
            from nfvo.flow.classical import classical_flow

            flow = classical_flow(gray1, gray2)
        elif self.method == "derivative":
            from nfvo.flow.classical import derivative_normal_flow

            flow = derivative_normal_flow(gray1, gray2)
        else:
            from nfvo.flow.peers import optical_flow

            flow = optical_flow(gray1, gray2, self.method)
        mask = mag >= self.min_gradient
        n = project_on_gradient(flow, g, mask)
        confidence = None if expected is None else (1.0 / (1.0 + expected)).astype(np.float32)
        # the derivative method yields normal flow directly: there is no optical flow to hand on
        return NormalFlow(n, g, mag, mask, confidence, expected, self.method,
                          None if self.method == "derivative" else flow)


def nflownet_flow(model, gray1: np.ndarray, gray2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NFlowNet's refined optical flow (H, W, 2) px and expected |error of n.g| (H, W) px for one pair."""
    import torch

    init = None
    if model.config.init == "dis":
        from nfvo.flow.peers import dis_flow

        init = torch.from_numpy(dis_flow(gray1, gray2, model.config.dis_preset)).permute(2, 0, 1)[None]
    with torch.inference_mode():
        flow, log_b = model(torch.from_numpy(gray1)[None, None], torch.from_numpy(gray2)[None, None], init)
    return flow[0].permute(1, 2, 0).numpy(), torch.exp(log_b[0, 0]).numpy()


def estimate_normal_flow(gray1, gray2, method: str = "nflownet", *, weights=None,
                         min_gradient: float = DEFAULT_MIN_GRADIENT) -> NormalFlow:
    """One-shot :class:`NormalFlowEstimator` call (loads the model each time; reuse an estimator in loops)."""
    return NormalFlowEstimator(method, weights, min_gradient)(gray1, gray2)
