"""What the frontend says about one frame pair: the layer's solution (:class:`LayerPose`), the trust region's
reference start (:class:`Reference`), the pair's final result (:class:`PairResult`, the rows of ``nfvo pose``) and
a frame's final pose (:class:`FramePose`, what the backend hands out)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

FAILED_POLICY = "repeat-previous"  # the policy of a pair whose motion could not be measured
FAILURE_FLAGS = ("too_few_pixels", "bad_start", "solver_error")


@dataclass(frozen=True)
class LayerPose:
    """The layer's chosen solution of one pair: V (3,) unit and Omega (3,) rad/frame (camera frame at i), its
    diagnostics (loss, violation rate, iterations, converged, reliable), the flags that were set (the layer's,
    ``solver_error``, ``rotation_jump``, ``no_motion``) and the name of the start it came from."""

    V: np.ndarray
    Omega: np.ndarray
    loss: float
    violation_rate: float
    iterations: int
    converged: bool
    reliable: bool
    flags: tuple[str, ...]
    init: str

    @classmethod
    def failed(cls, flag: str) -> LayerPose:
        """No solution: NaN motion for a numerical failure, zero motion otherwise."""
        fill = np.nan if flag == "solver_error" else 0.0
        return cls(np.full(3, fill), np.full(3, fill), float("nan"), float("nan"), 0, False, False, (flag,), "none")

    def to_state(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        return {**d, "V": self.V.tolist(), "Omega": self.Omega.tolist(), "flags": list(self.flags)}

    @classmethod
    def from_state(cls, d: dict) -> LayerPose:
        return cls(**{**d, "V": np.array(d["V"]), "Omega": np.array(d["Omega"]), "flags": tuple(d["flags"])})


@dataclass
class Reference:
    """The trust region of one pair: the start it falls back on (V (3,), Omega (3,) rad/frame, its name) and
    the rotations it is centred on, ``centres`` (M, 3) rad/frame (a solution may lie near any of them)."""

    V: np.ndarray
    Omega: np.ndarray
    name: str
    centres: np.ndarray


@dataclass(frozen=True, kw_only=True)
class PairResult:
    """One frame pair (i -> j) after the whole frontend.

    Attributes:
        index0, index1: frame positions in the sequence; t0, t1: their timestamps (s).
        V: (3,) unit translation direction, camera frame at i (zero for static / pure-rotation pairs).
        scale: metres per frame applied to V (1 for ``scale=none``).
        Omega: (3,) rad/frame, camera frame at i.
        T_rel: (4, 4) pose of camera j in camera i's frame as chained.
        layer: the cheirality layer's solution and diagnostics (``loss``, ``violation_rate``, ``iterations``,
            ``converged``, ``reliable``, ``flags``, ``init``: which start won).
        policy: what the chain used (``solved``, ``static``, ``pure-rotation``, ``prior``, ``repeat-previous``).
        valid_pixels: pixels the layer used. refined: the patch-depth refinement's pose was taken.
        ms: per-stage milliseconds.
    """

    index0: int
    index1: int
    t0: float
    t1: float
    V: np.ndarray
    scale: float
    Omega: np.ndarray
    T_rel: np.ndarray
    layer: LayerPose
    policy: str
    valid_pixels: int
    refined: bool = False
    ms: dict = field(default_factory=dict)

    @property
    def failed(self) -> bool:
        """The pair's motion could not be measured (its pose repeats the previous pair's)."""
        return self.policy == FAILED_POLICY and any(f in FAILURE_FLAGS for f in self.layer.flags)

    def row(self) -> dict:
        """Flat dict for CSV / JSON (keys :data:`CSV_COLUMNS`)."""
        return {name: get(self) for name, get in _COLUMNS.items()}

    def to_state(self) -> dict:
        """Every field, JSON-ready (arrays as lists), for a resume checkpoint."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        return {**d, "V": self.V.tolist(), "Omega": self.Omega.tolist(), "T_rel": self.T_rel.tolist(),
                "layer": self.layer.to_state()}

    @classmethod
    def from_state(cls, d: dict) -> PairResult:
        """Inverse of :meth:`to_state`."""
        arrays = {k: np.array(d[k], np.float64) for k in ("V", "Omega", "T_rel")}
        return cls(**{**d, **arrays, "layer": LayerPose.from_state(d["layer"])})


_COLUMNS = {
    "index0": lambda p: p.index0, "index1": lambda p: p.index1, "t0": lambda p: p.t0, "t1": lambda p: p.t1,
    "vx": lambda p: float(p.V[0]), "vy": lambda p: float(p.V[1]), "vz": lambda p: float(p.V[2]),
    "scale": lambda p: p.scale,
    "wx": lambda p: float(p.Omega[0]), "wy": lambda p: float(p.Omega[1]), "wz": lambda p: float(p.Omega[2]),
    "loss": lambda p: p.layer.loss, "violation_rate": lambda p: p.layer.violation_rate,
    "iterations": lambda p: p.layer.iterations, "converged": lambda p: p.layer.converged,
    "reliable": lambda p: p.layer.reliable, "flags": lambda p: "|".join(p.layer.flags), "init": lambda p: p.layer.init, "policy": lambda p: p.policy, "valid_pixels": lambda p: p.valid_pixels,
    "refined": lambda p: p.refined,
}
CSV_COLUMNS = tuple(_COLUMNS)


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
