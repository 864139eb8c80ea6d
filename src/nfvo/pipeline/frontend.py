"""One frame pair, as small steps: normal flow -> pixels -> starts -> cheirality layer -> trust region ->
patch-depth refinement -> step length -> degenerate-pair policy (:class:`Frontend`).

Conventions: poses camera-to-world ``T_wc`` (metres; camera x right, y down, z forward). A pair (i -> j) gives
``T_rel = T_wc(i)^-1 T_wc(j)`` built from the layer's unit V, the step length s and Omega as
``discrete_from_velocity(s V, Omega)`` (R = exp(Omega), t = s V), and the chain is ``T_wc(j) = T_wc(i) T_rel``.

Degenerate pairs (the layer's flags) never give a NaN pose (:func:`degenerate_policy`):

- ``no_motion`` (static pair): identity motion.
- ``pure_rotation``: the layer's Omega, translation zero (the direction is undetermined). A solve the layer
  calls unreliable whose flow a pure rotation explains as well as a translation does (:func:`only_turns`) is
  flagged so too: a hand-held or drone camera turning on the spot, where the layer's spurious direction fails.
- ``rotation_jump`` (every solution of the layer left the rotation trust region around the reference start):
  the reference start's pose, policy ``prior``.
- ``too_few_pixels``, ``bad_start``, ``solver_error`` (a numerical failure inside the layer), non-finite output,
  or a solve the layer calls unreliable while the previous pair was reliable: the previous pair's motion is
  repeated (constant velocity); identity for the first pair.

Where to change the start policy: :func:`choose_starts` (which starts the layer gets and which is the trust
region's reference) and :func:`select_in_trust_region` (which solution is kept).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from nfvo.errors import InputError, NfvoError
from nfvo.geometry.camera import Camera, working_camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.motion import discrete_from_velocity, velocity_from_discrete
from nfvo.pipeline.backend import step_length
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.pair import FAILED_POLICY, LayerPose, PairResult, Reference

LAYER_FLAGS = ("too_few_pixels", "no_motion", "pure_rotation", "bad_start")  # the layer's own
STATIC_FLOW_PX = 0.02  # px: the noise a flow without an error model is taken to have (see is_static)
TRUST_FRACTION = 0.5  # the trust region's radius grows to this fraction of a centre's own rotation
# the refinement's ftol = xtol = gtol (scipy's least squares): 1e-8 tied on the suite, 1e-5 cost the drone's ATE
REFINE_TOL = 1e-6


@dataclass
class Evidence:
    """What one pair's flow gives before any memory of earlier pairs: the NormalFlow (working size), the
    layer's pixels, the refinement's pixels and their patch labels, PoseNet's (V, Omega) or None, and the
    essential start (V, Omega) or None (camera frame at i; V unit, Omega rad/frame), and the pair's two frames as
    (H, W) float32 grey levels at the input size."""

    nf: object
    sample: object
    fine: object
    patches: np.ndarray
    prior: tuple | None
    essential: tuple | None
    image0: np.ndarray  # the direct window takes its own size of them
    image1: np.ndarray


# ----------------------------------------------------------------------------------------------- steps
def choose_starts(cfg: TrackConfig, sample, essential, prior, prev):
    """The layer's starts for one pair and the trust region's reference: (Start or None, Reference or None).

    ``auto`` offers every start there is (the five-point essential matrix of the flow's own optical flow,
    PoseNet's pose with ``posenet``, the previous pair's motion; where the essential matrix fails, the best
    pure rotation and the coarse search), accepts a solution near any of them but the search's
    (:func:`trust_excess`), and lets the refinement's own cost choose among the layer's solutions and the starts
    (:func:`patch_costs`). ``posenet``, ``essential`` and ``constant-velocity`` put their start first (the
    reference), followed by the previous pair's; ``search`` needs no prior at all.

    Args:
        cfg: the settings (``init``, ``previous_start``, ``search_*``).
        sample: the layer's :class:`~nfvo.pose.sampling.PixelSample` (calibrated units).
        essential: the essential start (V (3,) unit, Omega (3,) rad/frame), camera frame at i, or None
            (:func:`essential_evidence`).
        prior: PoseNet's (V metres/frame, Omega rad/frame), camera frame at i, or None.
        prev: the previous pair's (t (3,) metres/frame, Omega (3,) rad/frame), or None.
    """
    from nfvo.pose.cheirality import MIN_PIXELS
    from nfvo.pose.starts import Start, rotation_start, search_starts

    V, O, names = [], [], []

    def add(v, o, name):
        V.append(np.asarray(v, np.float64)), O.append(np.asarray(o, np.float64)), names.append(name)

    if essential is not None:
        add(*essential, "essential")
    if prior is not None and (cfg.init in ("posenet", "auto") or (cfg.init == "essential" and not names)):
        add(*prior, "posenet")
    moving_prev = prev is not None and np.linalg.norm(prev[0]) > 0
    if moving_prev and (cfg.init == "constant-velocity" or (cfg.init != "search" and cfg.previous_start)):
        add(*prev, "previous")
    if cfg.init == "auto" and "essential" not in names and len(sample) >= MIN_PIXELS:  # too little parallax
        add(prev[0] if moving_prev else np.array([0.0, 0.0, 1.0]), rotation_start(sample.n, sample.g, sample.xy),
            "rotation")
    if (cfg.init == "search" or (cfg.init == "auto" and "essential" not in names) or not names) \
            and len(sample) >= MIN_PIXELS:
        sub = slice(None, None, max(1, len(sample) // 800))  # the search needs no more pixels than this
        sv, so = search_starts(sample.n[sub], sample.g[sub], sample.xy[sub], sample.weights[sub],
                               directions=cfg.search_directions, best=cfg.search_best,
                               omega_prior=None if prev is None else prev[1])
        for v, o in zip(sv, so, strict=True):
            add(v, o, "search")
    if not names:
        return None, None
    ref = None
    if cfg.init != "search" and names[0] != "search":
        # auto: near any start but the coarse search's (a grid guess; on KITTI it offers the spurious yaw minimum)
        trusted = [o for o, name in zip(O, names, strict=True) if name != "search"]
        ref = Reference(V[0], O[0], names[0], np.stack(trusted) if cfg.init == "auto" else O[0][None])
    return Start(np.stack(V), np.stack(O), names), ref


def essential_evidence(cfg: TrackConfig, nf, K: np.ndarray, seed: int):
    """The essential start of the pair for ``init`` essential or auto (:func:`nfvo.pose.starts.essential_start` on
    the flow's own optical flow, pixels ranked by the flow's confidence, else its gradient; K (3, 3) pixels of
    the working frames), or None."""
    from nfvo.pose.starts import essential_start

    if cfg.init not in ("essential", "auto") or nf.flow is None:
        return None
    trust = nf.grad_mag if nf.confidence is None else nf.confidence
    return essential_start(nf.flow, np.where(nf.mask, trust, 0.0), K, seed=seed)


def trust_excess(Omega: np.ndarray, centres: np.ndarray, limit_deg: float) -> np.ndarray:
    """(K,) how far (rad/frame) each rotation Omega (K, 3) lies outside the trust region: the union of balls
    around ``centres`` (M, 3) rad/frame of radius max(``limit_deg``, TRUST_FRACTION x the centre's rotation) —
    a fast turn is measured less precisely, so its ball is larger; <= 0 inside."""
    Omega, centres = np.atleast_2d(np.asarray(Omega, np.float64)), np.atleast_2d(np.asarray(centres, np.float64))
    radius = np.maximum(np.radians(limit_deg), TRUST_FRACTION * np.linalg.norm(centres, axis=1))
    return (np.linalg.norm(Omega[:, None] - centres[None], axis=2) - radius[None]).min(1)


def select_in_trust_region(Omega: np.ndarray, loss: np.ndarray, best: int, centres: np.ndarray | None,
                           limit_deg: float | None) -> tuple[int, bool]:
    """The lowest-loss solution whose Omega lies in the trust region (:func:`trust_excess`); (index, jumped).

    The cheirality objective alone has spurious near-zero minima at large rotations traded against a lateral
    translation (the two fields look alike in a narrow field of view: on KITTI it prefers ~11 deg/frame of
    yaw with a sideways V to the true forward motion), so a solution may not move far from a good start.

    Args:
        Omega: (K, 3) rad/frame, the layer's solutions from each start. loss: (K,) their losses (NaN = failed).
        best: the index of the lowest loss overall (returned when there is no reference or limit).
        centres: (M, 3) or (3,) rad/frame, the rotations the region is centred on (:class:`Reference`), or None.
        limit_deg: the trust region's radius, deg/frame, or None.
    Returns:
        (index, jumped): jumped is True when every solution left the region (the index is then ``best``).
    """
    if centres is None or limit_deg is None:
        return best, False
    loss = np.where(np.isfinite(loss) & (trust_excess(Omega, centres, limit_deg) <= 0), loss, np.inf)
    if not np.isfinite(loss).any():
        return best, True
    return int(np.argmin(loss)), False


def is_static(nf, sample) -> bool:
    """The pair's normal flow is no larger than its own noise: median |n.g| over the layer's pixels at or below
    the median expected error there (:data:`STATIC_FLOW_PX` for a flow without an error model).

    Measured with NFlowNet: a standing camera (EuRoC) gives 0.2-2.3x its expected error (median 0.5), a car
    rolling at 8 cm/frame (rendered, 320x240) 1.7-4x, the slowest pair of the real moving sequences 30x.
    """
    if len(sample) == 0:
        return False
    rows, cols = sample.uv[:, 1], sample.uv[:, 0]
    noise = STATIC_FLOW_PX if nf.expected_error is None else float(np.median(nf.expected_error[rows, cols]))
    return float(np.median(np.abs(nf.magnitude[rows, cols]))) <= noise


def solve_layer(cfg: TrackConfig, sample, start, ref: Reference | None, rank=None) -> LayerPose:
    """The layer from every start (one batch), the trust region, and the chosen solution as a LayerPose.

    ``rank(V (K, 3), Omega (K, 3)) -> (K,)`` scores the solutions (lower = better; None: the layer's own loss).
    With a rank the starts themselves compete too (but the coarse search's grid points, which only seed the
    layer): the layer's objective has spurious minima that it can walk into from a good start (a KITTI pair went
    20 deg off from both of its starts, each of which the refinement's cost preferred). A start kept so is named
    ``<start>-kept``; its diagnostics are those of the layer's solve from it (so an unreliable solve still counts
    as one).
    """
    import torch

    from nfvo.pose.cheirality import LayerOptions
    from nfvo.pose.penalties import get_penalty
    from nfvo.pose.starts import solve_multistart

    try:
        with torch.inference_mode():  # nothing here is differentiated: no autograd bookkeeping per operation
            res, k = solve_multistart(sample, start, LayerOptions(get_penalty(cfg.penalty), max_iter=cfg.max_iter))
    except RuntimeError:  # a numerical failure of the solver (e.g. torch.linalg): one lost pair, not the run
        return LayerPose.failed("solver_error")
    V, Omega = res.V.double().numpy(), res.Omega.double().numpy()
    names, source = list(start.names), np.arange(len(start.names))  # the layer row each candidate comes from
    if rank is None:
        score = res.loss.double().numpy()
    else:
        kept = np.flatnonzero([name != "search" for name in start.names])
        V = np.concatenate([V, start.V[kept] / np.linalg.norm(start.V[kept], axis=1, keepdims=True)])
        Omega = np.concatenate([Omega, start.Omega[kept]])
        names += [f"{start.names[i]}-kept" for i in kept]
        source = np.concatenate([source, kept])
        score = rank(V, Omega)
        k = int(np.argmin(np.where(np.isfinite(score), score, np.inf)))
    k, jumped = select_in_trust_region(Omega, score, k, None if ref is None else ref.centres, cfg.max_rotation_change)
    row = res[int(source[k])]
    flags = tuple(f for f in LAYER_FLAGS if row[f])
    pose = LayerPose(np.asarray(V[k], np.float64), np.asarray(Omega[k], np.float64), float(row["loss"]),
                     float(row["violation_rate"]), int(row["iterations"]), bool(row["converged"]),
                     bool(row["reliable"]), flags, names[k])
    if not jumped:
        return pose
    # every solution left the trust region: keep the reference start
    V = ref.V / max(np.linalg.norm(ref.V), 1e-12)
    return LayerPose(V, ref.Omega.copy(), pose.loss, pose.violation_rate, pose.iterations, pose.converged, False,
                     (*flags, "rotation_jump"), ref.name)


def refine_sample(cfg: TrackConfig, nf, work: Camera, seed: int):
    """The refinement's pixels (:class:`~nfvo.pose.sampling.PixelSample`): the best ``refine_keep`` by
    ``score``, at most ``refine_pixels``, and their patch labels on the refinement's grid."""
    from nfvo.pose.patchdepth import PATCH_FRACTION, grid_patches
    from nfvo.pose.sampling import sample_pixels

    s = sample_pixels(nf, work, max_pixels=cfg.refine_pixels, keep=cfg.refine_keep, score=cfg.score, seed=seed)
    return s, grid_patches(s.uv, PATCH_FRACTION * work.width) if len(s) else np.zeros(0, np.int64)


def patch_costs(sample, patches: np.ndarray, V: np.ndarray, Omega: np.ndarray) -> np.ndarray:
    """The refinement's robust cost (K,) at K candidate motions V (K, 3) (any norm, sign as given) and Omega (K, 3)
    rad/frame, camera frame at i: one positive inverse depth per patch, residuals in expected errors (NaN where
    the sample is too small)."""
    from nfvo.pose.patchdepth import PatchProblem

    if len(sample) < 6:
        return np.full(len(V), np.nan)
    prob = PatchProblem(sample.n.astype(np.float64), sample.g.astype(np.float64), sample.xy.astype(np.float64),
                        patches, 1.0 / sample.sigma.astype(np.float64))
    return np.array([prob.cost(v / max(np.linalg.norm(v), 1e-12), o, 1.0) for v, o in zip(V, Omega, strict=True)])


def only_turns(sample, patches: np.ndarray, V: np.ndarray, Omega: np.ndarray) -> bool:
    """Whether a pure rotation explains the refinement's pixels as well as a translation along V (unit, camera
    frame at i) does: :func:`nfvo.pose.steps.translation_evidence` below its threshold, Omega (3,) rad/frame.
    False where the motion is not finite or the sample is too small to tell."""
    from nfvo.pose.cheirality import MIN_PIXELS
    from nfvo.pose.steps import TURN_EVIDENCE, translation_evidence

    if len(sample) < MIN_PIXELS or not (np.isfinite(V).all() and np.isfinite(Omega).all()):
        return False
    labels, patch = np.unique(patches, return_inverse=True)
    evidence = translation_evidence(sample.n.astype(np.float64), sample.g.astype(np.float64),
                                    sample.xy.astype(np.float64), 1.0 / sample.sigma.astype(np.float64), patch,
                                    len(labels), V / max(np.linalg.norm(V), 1e-12), Omega)
    return evidence < TURN_EVIDENCE


def refine_pose(cfg: TrackConfig, sample, patches: np.ndarray, V: np.ndarray, Om: np.ndarray,
                centres: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, bool]:
    """(V, Omega, taken) after :func:`nfvo.pose.patchdepth.patch_depth_pose` from the layer's (V, Omega) (camera
    frame at i, unit V, rad/frame) on the refinement's sample (:func:`refine_sample`); the layer's pose where
    there are too few pixels or the refined rotation leaves the trust region around ``centres`` (M, 3)."""
    from nfvo.pose.cheirality import MIN_PIXELS
    from nfvo.pose.patchdepth import patch_depth_pose

    if len(sample) < MIN_PIXELS:
        return V, Om, False
    s = sample
    r = patch_depth_pose(s.n, s.g, s.xy, patches, V, Om, sigma=s.sigma, tol=REFINE_TOL)
    limit = cfg.max_rotation_change
    if not (np.isfinite(r.V).all() and np.isfinite(r.Omega).all()) or (
            centres is not None and limit is not None and trust_excess(r.Omega, centres, limit)[0] > 0):
        return V, Om, False
    return r.V, r.Omega, True


def degenerate_policy(V, scale: float, Om, flags, reliable: bool, prev, prev_reliable: bool):
    """The policy of the module docstring: (V (3,) unit or zero, scale, Omega (3,), policy name).

    Args:
        V: (3,) the solved direction (any norm); scale: its step length; Om: (3,) rad/frame; flags: the pair's
            flags; reliable: the layer's verdict; prev: the previous pair's (t, Omega) or None; prev_reliable:
            whether that pair was solved and reliable.
    """
    finite = np.isfinite(V).all() and np.isfinite(Om).all() and np.isfinite(scale)
    if finite and "no_motion" in flags:
        return np.zeros(3), 0.0, np.zeros(3), "static"
    if finite and "pure_rotation" in flags:
        return np.zeros(3), 0.0, Om, "pure-rotation"
    if finite and "rotation_jump" in flags:
        return V, scale, Om, "prior"
    if not finite or any(f in flags for f in ("too_few_pixels", "bad_start")) or (not reliable and prev_reliable):
        if prev is None:
            return np.zeros(3), 0.0, np.zeros(3), FAILED_POLICY
        t, w = prev
        s = float(np.linalg.norm(t))
        return (t / s if s > 0 else np.zeros(3)), s, w.copy(), FAILED_POLICY
    return V / np.linalg.norm(V), scale, Om, "solved"


def groundtruth_normal_flow(f0, f1, gray0_work: np.ndarray, work: Camera):
    """NormalFlow of the pair (two frames with depth and ground-truth poses) at the working resolution, with the
    estimators' gradient threshold (:func:`nfvo.flow.groundtruth.normal_flow_from_depth`)."""
    import cv2

    from nfvo.flow.groundtruth import normal_flow_from_depth

    if f0.depth is None or f1.depth is None or f0.gt_pose is None or f1.gt_pose is None:
        raise InputError(f"{f0.path}: ground-truth normal flow needs depth and ground-truth poses for every frame")
    size = (work.width, work.height)
    d0, d1 = (d if d.shape[::-1] == size else cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
              for d in (f0.depth, f1.depth))
    return normal_flow_from_depth(gray0_work, d0, d1, inverse(f0.gt_pose) @ f1.gt_pose, work)


# ----------------------------------------------------------------------------------------------- the frontend
class _Clock:
    """Accumulates milliseconds per stage into ``ms``."""

    def __init__(self, ms: dict):
        self.ms, self.t = ms, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (now - self.t)
        self.t = now


class Frontend:
    """Relative motion of consecutive frame pairs of one camera (see the module docstring).

    Holds the networks and the previous pair's motion (for the previous-pair start and the degenerate policy).
    Call it with consecutive frames in order; :meth:`state` / :meth:`restore` carry that memory across a resume.
    """

    def __init__(self, camera: Camera, config: TrackConfig):
        from nfvo.flow.infer import NormalFlowEstimator
        from nfvo.flow.registry import REGISTRY, resolve_flow

        config.validate()
        if config.device == "cuda":
            import torch

            if not torch.cuda.is_available():
                raise NfvoError("`device` cuda: no CUDA device is available; use cpu")
        self.config, self.camera = config, camera
        self.work = working_camera(camera, config.work_width, config.work_height)
        self.flow_method = resolve_flow(config.flow)
        self.flow = None
        method = REGISTRY.get(self.flow_method)  # None for groundtruth: not an estimator of image pairs
        if method is not None:
            self.flow = NormalFlowEstimator(self.flow_method, config.flow_weights if method.takes_weights else None)
        self.posenet = None
        if config.posenet or config.init == "posenet" or config.scale == "posenet":
            from nfvo.pose.posenet import load_posenet

            self.posenet = load_posenet(config.posenet_weights, device=config.device)
        self.scorer = None  # the learned confidence scorer, for external flows ranked or weighted by confidence
        if "confidence" in (config.score, config.weighting) and method is not None and not method.error_model:
            from nfvo.flow.confidence import load_confidence

            self.scorer = load_confidence()
        if config.refine == "patch":
            import scipy.optimize  # noqa: F401  (its import, ~0.4 s, is start-up, not the first pair's time)
        self.prev: tuple[np.ndarray, np.ndarray] | None = None  # (t, Omega) of the previous pair's T_rel
        self.prev_reliable = False

    def state(self) -> dict:
        """The memory of the previous pair, JSON-ready."""
        return {"prev": None if self.prev is None else [self.prev[0].tolist(), self.prev[1].tolist()],
                "prev_reliable": self.prev_reliable}

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state`'s output."""
        p = state.get("prev")
        self.prev = None if p is None else (np.array(p[0]), np.array(p[1]))
        self.prev_reliable = bool(state.get("prev_reliable", False))

    def normal_flow(self, f0, f1, grays=None):
        """NormalFlow of the pair (two :class:`~nfvo.io.sequences.Frame`) at the working resolution (``grays``:
        the two frames at the working size where already made)."""
        g0, g1 = grays if grays is not None else (self._work_gray(f) for f in (f0, f1))
        if self.flow_method == "groundtruth":
            return groundtruth_normal_flow(f0, f1, g0, self.work)
        nf = self.flow(g0, g1)
        if self.scorer is not None:
            from nfvo.pose.sampling import with_scorer_confidence

            nf = with_scorer_confidence(nf, g0, g1, self.scorer)
        return nf

    def evidence(self, f0, f1, ms: dict | None = None) -> Evidence:
        """What the pair's flow alone gives (no memory of earlier pairs is read, so a prefetching thread can
        compute it for the next pair while this one is solved); ``ms`` receives its stages' milliseconds."""
        cfg, seed = self.config, int(f0.index)
        clock = _Clock({} if ms is None else ms)
        grays = tuple(self._work_gray(f) for f in (f0, f1))
        nf = self.normal_flow(f0, f1, grays)
        clock.lap("flow")
        from nfvo.pose.sampling import sample_pixels

        sample = sample_pixels(nf, self.work, max_pixels=cfg.max_pixels, keep=cfg.keep, score=cfg.score,
                               weighting=cfg.weighting, seed=seed)
        fine, patches = refine_sample(cfg, nf, self.work, seed)
        clock.lap("sample")
        prior = None if self.posenet is None else self.posenet.predict(nf, self.work)
        essential = essential_evidence(cfg, nf, self.work.K, seed)
        clock.lap("evidence")
        return Evidence(nf, sample, fine, patches, prior, essential, f0.gray, f1.gray)

    def timed_evidence(self, f0, f1):
        """(Evidence, per-stage milliseconds) of the pair, for a prefetching thread."""
        ms: dict = {}
        return self.evidence(f0, f1, ms), ms

    def _work_gray(self, frame) -> np.ndarray:
        if (self.work.width, self.work.height) == (self.camera.width, self.camera.height):
            return frame.gray
        import cv2

        return cv2.resize(frame.gray, (self.work.width, self.work.height), interpolation=cv2.INTER_AREA)

    def __call__(self, f0, f1, ms: dict | None = None, evidence: Evidence | None = None) -> PairResult:
        """Motion of the pair (f0 -> f1), two frames of one camera; ``evidence``: the pair's :meth:`evidence`
        when already computed (prefetched); ``ms`` receives per-stage milliseconds."""
        from nfvo.pose.cheirality import MIN_PIXELS

        cfg = self.config
        ms = {} if ms is None else ms
        ev = evidence if evidence is not None else self.evidence(f0, f1, ms)
        nf, sample, fine, patches, prior = ev.nf, ev.sample, ev.fine, ev.patches, ev.prior
        clock = _Clock(ms)
        start, ref = choose_starts(cfg, sample, ev.essential, prior, self.prev)
        clock.lap("init")
        if start is None or len(sample) < MIN_PIXELS:
            layer = LayerPose.failed("too_few_pixels")
        elif is_static(nf, sample):
            layer = LayerPose(np.zeros(3), np.zeros(3), 0.0, 0.0, 0, True, False, ("no_motion",), "none")
        else:  # "auto" lets the refinement's own cost choose among the layer's solutions and the starts
            rank = (lambda V, O: patch_costs(fine, patches, V, O)) if cfg.init == "auto" else None
            layer = solve_layer(cfg, sample, start, ref, rank)
        clock.lap("solve")
        V, Om, refined = layer.V, layer.Omega, False
        if cfg.refine == "patch" and not layer.flags and np.isfinite(V).all() and np.isfinite(Om).all():
            V, Om, refined = refine_pose(cfg, fine, patches, V, Om, None if ref is None else ref.centres)
        clock.lap("refine")
        if not layer.reliable and not layer.flags and only_turns(fine, patches, V, Om):
            layer = replace(layer, flags=("pure_rotation",))
        scale = step_length(cfg.scale, f0, f1, prior, self.prev)
        V, scale, Om, policy = degenerate_policy(V, scale, Om, layer.flags, layer.reliable, self.prev,
                                                 self.prev_reliable)
        T_rel = discrete_from_velocity(scale * V, Om)[0]
        t, w = velocity_from_discrete(T_rel[None])
        self.prev, self.prev_reliable = (t[0], w[0]), policy == "solved" and layer.reliable
        return PairResult(index0=int(f0.index), index1=int(f1.index), t0=float(f0.timestamp),
                          t1=float(f1.timestamp), V=V, scale=float(scale), Omega=Om, T_rel=T_rel, layer=layer,
                          policy=policy, valid_pixels=len(sample), refined=refined, ms=ms)

