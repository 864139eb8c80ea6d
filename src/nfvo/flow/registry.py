"""The flow registry: every normal-flow method by name, how to build it, and what it yields.

Everything that picks a flow method by its name goes through :data:`REGISTRY`:
:class:`nfvo.flow.infer.NormalFlowEstimator`, the backward flow of the confidence scorer
(:func:`compute_flow`), and :func:`resolve_flow` for ``auto``. Importing this module is cheap (no NumPy, no
torch, no OpenCV): each builder imports what its method needs when it is called.

Adding a flow method, say ``mine``:

1. append ``"mine"`` to ``FLOW_METHODS`` in :mod:`nfvo.choices` (the command line offers it from there);
2. write its builder here: ``_mine(weights)`` returns a function ``(gray1, gray2) -> (flow, expected_error)``
   with gray1, gray2 (H, W) float32 grey levels 0-255 of frames 1 and 2, flow (H, W, 2) float32 pixels of
   frame 1 -> 2, and expected_error (H, W) float32 px or None (see :class:`FlowMethod` for both);
3. add ``"mine": FlowMethod(_mine, optical=True, error_model=False)`` to :data:`REGISTRY`.

tests/test_flow_registry.py checks that the registry and ``FLOW_METHODS`` name the same methods.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from nfvo.checkpoint import shipped
from nfvo.choices import FLOW_METHODS, TRACK_FLOWS
from nfvo.errors import NfvoError


@dataclass(frozen=True)
class FlowMethod:
    """One entry of the registry.

    Attributes:
        build: ``build(weights) -> flow_fn``; ``flow_fn(gray1, gray2) -> (flow, expected_error)``. flow:
            (H, W, 2) float32 pixels of frame 1 -> 2, the optical flow when ``optical``, else the normal-flow
            vectors themselves (along the gradient of frame 1). expected_error: (H, W) float32 predicted mean
            |error of n.g| in pixels when ``error_model``, else None.
        optical: the method yields an optical flow (which can be projected, warped, scored by the confidence
            scorer); False for a method that yields normal flow only.
        error_model: the method predicts its own per-pixel error (no external scorer needed).
        takes_weights: ``build`` accepts a checkpoint path (None: the shipped one); others take None only.
    """

    build: Callable
    optical: bool
    error_model: bool
    takes_weights: bool = False


def _nflownet(weights):
    from nfvo.flow.nflownet import load_nflownet, nflownet_flow

    model, _ = load_nflownet(weights)
    return lambda gray1, gray2: nflownet_flow(model, gray1, gray2)


def _without_error_model(flow):
    """A builder of ``flow(gray1, gray2) -> (H, W, 2) px`` as a method without an error model."""
    return lambda weights: lambda gray1, gray2: (flow(gray1, gray2), None)


def _classical(gray1, gray2):
    from nfvo.flow.classical import classical_flow

    return classical_flow(gray1, gray2)


def _derivative(gray1, gray2):
    from nfvo.flow.classical import derivative_normal_flow

    return derivative_normal_flow(gray1, gray2)


def _opencv(method: str):
    """``optical_flow(gray1, gray2, method)`` of :mod:`nfvo.flow.opencv` as a flow function (H, W, 2 px)."""

    def flow(gray1, gray2):
        from nfvo.flow.opencv import optical_flow as peer_flow

        return peer_flow(gray1, gray2, method)

    return flow


REGISTRY: dict[str, FlowMethod] = {
    "nflownet": FlowMethod(_nflownet, optical=True, error_model=True, takes_weights=True),
    "classical": FlowMethod(_without_error_model(_classical), optical=True, error_model=False),
    "derivative": FlowMethod(_without_error_model(_derivative), optical=False, error_model=False),
    **{name: FlowMethod(_without_error_model(_opencv(name)), optical=True, error_model=False)
       for name in ("dis-fast", "dis-medium", "farneback")},
}


def flow_method(name: str) -> FlowMethod:
    """The registry entry of ``name`` (one of ``FLOW_METHODS``); NfvoError for another name."""
    if name not in REGISTRY:
        raise NfvoError(f"unknown normal-flow method {name!r}; choose one of {', '.join(FLOW_METHODS)}")
    return REGISTRY[name]


def scorable_methods() -> tuple[str, ...]:
    """The methods, in ``FLOW_METHODS`` order, whose optical flow the confidence scorer rates: those that yield
    optical flow and have no error model of their own."""
    return tuple(m for m in FLOW_METHODS if REGISTRY[m].optical and not REGISTRY[m].error_model)


def compute_flow(name: str, gray1, gray2):
    """(H, W, 2) float32 optical flow in pixels of frame 1 -> 2 by method ``name`` (its shipped weights, if
    any: the model is loaded on every call, so hold ``flow_method(name).build(None)`` in a loop instead).

    Args:
        gray1, gray2: (H, W) grey levels 0-255 of frames 1 and 2.
    Raises:
        NfvoError: an unknown method, or one that yields no optical flow (``derivative``).
    """
    entry = flow_method(name)
    if not entry.optical:
        raise NfvoError(f"normal-flow method {name} yields no optical flow")
    return entry.build(None)(gray1, gray2)[0]


def resolve_flow(name: str) -> str:
    """The flow that ``name`` (one of ``TRACK_FLOWS``, or of ``FLOW_METHODS``) stands for: ``auto`` is
    ``nflownet`` when the shipped NFlowNet checkpoint exists, else ``dis-medium``; any other name is itself.

    Examples:
        >>> resolve_flow("dis-fast")
        'dis-fast'
        >>> resolve_flow("auto") in ("nflownet", "dis-medium")
        True
    """
    if name not in TRACK_FLOWS and name not in REGISTRY:
        raise NfvoError(f"unknown flow {name!r}; choose one of {', '.join(TRACK_FLOWS)}")
    if name != "auto":
        return name
    return "nflownet" if shipped("nflownet.pt").is_file() else "dis-medium"
