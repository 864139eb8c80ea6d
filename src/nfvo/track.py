"""The pipeline: sequence -> normal flow -> init -> cheirality -> patch-depth refinement -> scale -> chained
trajectory, streamed and resumable.

Conventions: poses camera-to-world ``T_wc`` (metres; camera x right, y down, z forward). A pair (i -> j) gives
``T_rel = T_wc(i)^-1 T_wc(j)`` built from the layer's unit V, the scale s and Omega as
``discrete_from_velocity(s V, Omega)`` (R = exp(Omega), t = s V), and the chain is ``T_wc(j) = T_wc(i) T_rel``.

Degenerate pairs (the layer's flags) never give a NaN pose:

- ``no_motion`` (static pair): identity motion.
- ``pure_rotation``: the layer's Omega, translation zero (the direction is undetermined).
- ``rotation_jump`` (every solution of the layer left the rotation trust region around the prior): the prior
  (PoseNet's pose, or the previous pair's for ``constant-velocity``), policy ``prior``.
- ``too_few_pixels``, ``bad_start``, ``solver_error`` (a numerical failure inside the layer), non-finite output,
  or a solve the layer calls unreliable while the previous pair was reliable: the previous pair's motion is repeated (constant velocity); identity for the first pair.

Streaming: one pose line is appended (and flushed) to ``OUT.partial`` per frame, with the full-precision state
(last pose, last motion) in ``OUT.partial.state.json``; at the end ``OUT.partial`` is renamed to ``OUT``. Memory
does not grow with the sequence. ``resume=True`` continues from the state file, so a killed run finishes with the
same bytes as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nfvo.choices import REFINES, SCALES
from nfvo.choices import TRACK_FLOWS as FLOWS  # noqa: F401
from nfvo.errors import InputError, NfvoError
from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse, matrix_to_quat
from nfvo.geometry.motion import discrete_from_velocity, velocity_from_discrete

FLAGS = ("too_few_pixels", "no_motion", "pure_rotation", "bad_start")  # the layer's; the pipeline adds
# "solver_error" (numerical failure inside the layer) and "rotation_jump" (every solution left the trust region)
STAGES = ("read", "flow", "flow_wait", "sample", "init", "solve", "refine", "write")


@dataclass
class TrackConfig:
    """Settings of the pipeline (defaults are the benchmarked ones; see benchmarks/vo_accuracy.py).

    Attributes:
        flow: normal-flow method; ``auto`` = NFlowNet when its checkpoint is shipped, else ``dis-medium``;
            ``groundtruth`` = from depth and ground-truth poses (an upper bound for evaluation only).
        flow_weights: NFlowNet checkpoint (None: shipped).
        init: ``posenet`` | ``search`` | ``constant-velocity`` | ``essential`` (:mod:`nfvo.pose.init`). PoseNet is
            the default: with the refinement ``essential`` is a little better on KITTI (direction 0.74 vs 0.84 deg)
            and worse on TartanAir P000 (6.6 vs 5.5 deg); offering both starts to the layer was worse than either
            alone on one of them (measured before the refinement).
        scale: ``posenet`` (|V| of PoseNet), ``gt`` (step length from ground truth: evaluation protocol), ``none``.
        posenet_weights: PoseNet checkpoint (None: shipped).
        work_width, work_height: flow and pose run on the frames shrunk (area, aspect kept, intrinsics scaled) to
            fit in this box, never enlarged: 640x480 -> 320x240, KITTI's 1241x376 -> 640x194. A height box keeps
            wide frames from being starved of rows (KITTI at 320x97 had 3x the direction error of 640x194).
        max_pixels, keep, score, weighting: pixel selection (:func:`nfvo.pose.sampling.sample_pixels`). With
            ``score`` or ``weighting`` ``confidence``, NFlowNet's own error head is used; an external flow
            (dis-*, classical) is scored by the learned scorer :mod:`nfvo.flow.confidence` (one backward flow and a
            44k-parameter U-Net per pair). Default: confidence ranking, best 50 % kept (benchmarks/vo_accuracy.py:
            KITTI s1 rotation 0.61 -> 0.15 deg/frame, synthetic drives direction 3.4 -> 1.6 deg).
        search_directions, search_best: the coarse search grid and how many of its starts the layer refines.
        max_rotation_change: trust region (deg/frame) of the layer's Omega around PoseNet's (or the previous pair's
            for ``constant-velocity``); None disables it. See :meth:`PairEstimator._select`.
        refine, refine_keep, refine_pixels: ``patch`` refines the layer's pose with :mod:`nfvo.pose.patchdepth`
            (one positive inverse depth per patch, residuals in expected errors) on its own sample: the best
            ``refine_keep`` of the pixels by ``score``, at most ``refine_pixels``. Kept only when its rotation
            stays inside the trust region. benchmarks/pose_from_flow.py: NFlowNet + its head, best 25 %: 1.98 deg
            / 0.082 deg/frame against the layer's 5.65 / 0.204 (P000 80-98); ``none`` skips it.
        max_iter: cheirality LM iteration limit. previous_start: with ``init=posenet``, the previous pair's
            solution is a second start of the layer (one more solve in the batch). penalty: the layer's penalty (robust ones for outlier flow).
        threads: torch threads (1 is fastest for this batch size).
        prefetch: the next pair's normal flow is computed in a second thread while this pair is solved (the
            output is the same bytes either way; stage ``flow`` is then the worker's time, ``flow_wait`` what the
            chain waited for it).
        device: ``cpu`` or ``cuda`` (networks only; the layer's small solves stay on the CPU).
    """

    flow: str = "auto"
    flow_weights: str | None = None
    init: str = "posenet"
    scale: str = "posenet"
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

    def fingerprint(self) -> str:
        """Hash of the settings that change the output (a resumed run must use the same)."""
        d = asdict(self)
        d.pop("device")
        d.pop("prefetch")  # the same bytes either way
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class PairResult:
    """One frame pair (i -> j) after the whole chain.

    Attributes:
        index0, index1: frame positions in the sequence; t0, t1: their timestamps (s).
        V: (3,) unit translation direction, camera frame at i (zero for static / pure-rotation pairs).
        scale: metres per frame applied to V (1 for ``scale=none``).
        Omega: (3,) rad/frame, camera frame at i.
        T_rel: (4, 4) pose of camera j in camera i's frame as chained.
        loss, violation_rate, iterations, converged, reliable: the cheirality layer's diagnostics.
        flags: the layer's degeneracy flags that were set.
        init: which start won (``posenet``, ``previous``, ``search``, ``essential``); policy: what the chain used
            (``solved``, ``static``, ``pure-rotation``, ``prior``, ``repeat-previous``).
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
    loss: float
    violation_rate: float
    iterations: int
    converged: bool
    reliable: bool
    flags: list[str]
    init: str
    policy: str
    valid_pixels: int
    refined: bool = False
    ms: dict = field(default_factory=dict)

    def row(self) -> dict:
        """Flat dict for CSV / JSON."""
        return {
            "index0": self.index0, "index1": self.index1, "t0": self.t0, "t1": self.t1,
            "vx": float(self.V[0]), "vy": float(self.V[1]), "vz": float(self.V[2]), "scale": self.scale,
            "wx": float(self.Omega[0]), "wy": float(self.Omega[1]), "wz": float(self.Omega[2]),
            "loss": self.loss, "violation_rate": self.violation_rate, "iterations": self.iterations,
            "converged": self.converged, "reliable": self.reliable, "flags": "|".join(self.flags),
            "init": self.init, "policy": self.policy, "valid_pixels": self.valid_pixels, "refined": self.refined,
        }


CSV_COLUMNS = list(PairResult(0, 0, 0.0, 0.0, np.zeros(3), 0.0, np.zeros(3), np.eye(4), 0.0, 0.0, 0, False, False,
                              [], "", "", 0).row())


def resolve_flow(method: str) -> str:
    """``auto`` -> ``nflownet`` when the shipped checkpoint exists, else ``dis-medium``."""
    if method != "auto":
        return method
    return "nflownet" if (Path(__file__).parent / "weights" / "nflownet.pt").is_file() else "dis-medium"


def working_camera(camera: Camera, max_width: int, max_height: int) -> Camera:
    """The camera of the frames shrunk to fit in max_width x max_height (aspect kept), or ``camera`` if they fit."""
    s = min(max_width / camera.width, max_height / camera.height)
    if s >= 1:
        return camera
    return camera.resized(max(1, int(round(camera.width * s))), max(1, int(round(camera.height * s))))


def _resize(gray: np.ndarray, camera: Camera, work: Camera) -> np.ndarray:
    if (work.width, work.height) == (camera.width, camera.height):
        return gray
    import cv2

    return cv2.resize(gray, (work.width, work.height), interpolation=cv2.INTER_AREA)


class PairEstimator:
    """Relative motion of frame pairs: normal flow -> pixels -> starts -> cheirality -> scale -> policy.

    Holds the networks and the previous pair's motion (for ``constant-velocity`` starts and the degenerate
    policy). Call :meth:`__call__` with consecutive frames in order.
    """

    def __init__(self, camera: Camera, config: TrackConfig):
        import torch

        from nfvo.pose.init import INITS

        if config.init not in INITS:
            raise NfvoError(f"unknown --init {config.init!r}; choose one of {', '.join(INITS)}")
        if config.refine not in REFINES:
            raise NfvoError(f"unknown --refine {config.refine!r}; choose one of {', '.join(REFINES)}")
        if config.scale not in SCALES:
            raise NfvoError(f"unknown --scale {config.scale!r}; choose one of {', '.join(SCALES)}")
        if config.device == "cuda" and not torch.cuda.is_available():
            raise NfvoError("--device cuda: no CUDA device is available; use --device cpu")
        torch.set_num_threads(config.threads)
        self.config = config
        self.camera = camera
        self.work = working_camera(camera, config.work_width, config.work_height)
        self.flow_method = resolve_flow(config.flow)
        self.flow = None
        if self.flow_method != "groundtruth":
            from nfvo.flow.infer import NormalFlowEstimator

            weights = config.flow_weights if self.flow_method == "nflownet" else None
            self.flow = NormalFlowEstimator(self.flow_method, weights)
        self.posenet = None
        if config.init == "posenet" or config.scale == "posenet":
            from nfvo.pose.posenet import load_posenet

            self.posenet = load_posenet(config.posenet_weights, device=config.device)
        self.scorer = None  # the learned confidence scorer, for external flows ranked or weighted by confidence
        if "confidence" in (config.score, config.weighting) and self.flow_method not in ("nflownet", "groundtruth"):
            from nfvo.flow.confidence import load_confidence

            self.scorer = load_confidence()
        if config.refine == "patch":
            import scipy.optimize  # noqa: F401  (its import, ~0.4 s, is start-up, not the first pair's time)
        self.prev: tuple[np.ndarray, np.ndarray] | None = None  # (t, Omega) of the previous pair's T_rel
        self.prev_reliable = False

    # state for --resume ----------------------------------------------------------------------------
    def state(self) -> dict:
        return {"prev": None if self.prev is None else [self.prev[0].tolist(), self.prev[1].tolist()],
                "prev_reliable": self.prev_reliable}

    def restore(self, state: dict) -> None:
        p = state.get("prev")
        self.prev = None if p is None else (np.array(p[0]), np.array(p[1]))
        self.prev_reliable = bool(state.get("prev_reliable", False))

    # ------------------------------------------------------------------------------------------------
    def normal_flow(self, f0, f1):
        """NormalFlow of the pair at the working resolution."""
        g0 = _resize(f0.gray, self.camera, self.work)
        g1 = _resize(f1.gray, self.camera, self.work)
        if self.flow_method != "groundtruth":
            nf = self.flow(g0, g1)
            if self.scorer is not None:
                from nfvo.pose.sampling import with_scorer_confidence

                nf = with_scorer_confidence(nf, g0, g1, self.scorer)
            return nf
        return groundtruth_normal_flow(f0, f1, g0, self.camera, self.work)

    def timed_normal_flow(self, f0, f1):
        """(NormalFlow, milliseconds) of the pair, for the prefetching thread."""
        t = time.perf_counter()
        nf = self.normal_flow(f0, f1)
        return nf, 1e3 * (time.perf_counter() - t)

    def __call__(self, f0, f1, ms: dict | None = None, nf=None) -> PairResult:
        """Motion of the pair (f0 -> f1), two :class:`~nfvo.io.sequences.Frame` objects of one camera; ``nf``:
        their normal flow when already computed (prefetched)."""
        import torch

        from nfvo.pose.cheirality import MIN_PIXELS
        from nfvo.pose.init import Start, essential_start, search_starts, solve_multistart
        from nfvo.pose.sampling import sample_pixels

        cfg = self.config
        ms = {} if ms is None else ms
        clock = time.perf_counter()

        def lap(name):
            nonlocal clock
            now = time.perf_counter()
            ms[name] = ms.get(name, 0.0) + 1e3 * (now - clock)
            clock = now

        if nf is None:
            nf = self.normal_flow(f0, f1)
            lap("flow")
        sample = sample_pixels(nf, self.work, max_pixels=cfg.max_pixels, keep=cfg.keep, score=cfg.score,
                               weighting=cfg.weighting, seed=int(f0.index))
        lap("sample")
        prior = None
        if self.posenet is not None:
            prior = self.posenet.predict(nf, self.work)  # (V metres/frame, Omega rad/frame)
        starts_V, starts_O, names = [], [], []
        if cfg.init == "essential" and nf.flow is not None:
            trust = nf.grad_mag if nf.confidence is None else nf.confidence
            es = essential_start(nf.flow, np.where(nf.mask, trust, 0.0), self.work.K, seed=int(f0.index))
            if es is not None:
                starts_V.append(es[0]), starts_O.append(es[1]), names.append("essential")
        if prior is not None and (cfg.init == "posenet" or (cfg.init == "essential" and not names)):
            starts_V.append(prior[0]), starts_O.append(prior[1]), names.append("posenet")
        if ((cfg.init == "constant-velocity" or (cfg.init in ("posenet", "essential") and cfg.previous_start))
                and self.prev is not None and np.linalg.norm(self.prev[0]) > 0):
            starts_V.append(self.prev[0]), starts_O.append(self.prev[1]), names.append("previous")
        if (cfg.init == "search" or not names) and len(sample) >= MIN_PIXELS:
            sub = slice(None, None, max(1, len(sample) // 800))  # the search needs no more pixels than this
            V, O = search_starts(sample.n[sub], sample.g[sub], sample.xy[sub], sample.weights[sub],
                                 directions=cfg.search_directions, best=cfg.search_best,
                                 omega_prior=None if self.prev is None else self.prev[1])
            starts_V.extend(V), starts_O.extend(O), names.extend(["search"] * len(V))
        # the reference rotation of the trust region: PoseNet's, else the previous pair's (none for search)
        ref = None
        if cfg.init != "search" and names and names[0] in ("posenet", "previous", "essential"):
            ref = (np.asarray(starts_V[0], np.float64), np.asarray(starts_O[0], np.float64), names[0])
        lap("init")
        flags: list[str] = []
        if len(sample) < MIN_PIXELS or not names:
            flags = ["too_few_pixels"]
            V, Om, loss, viol, iters, conv, reliable, won = np.zeros(3), np.zeros(3), float("nan"), float("nan"), \
                0, False, False, "none"
        else:
            start = Start(np.asarray(starts_V, np.float64), np.asarray(starts_O, np.float64), names)
            try:
                with torch.no_grad():
                    res, k = solve_multistart(sample, start, max_iter=cfg.max_iter, penalty=cfg.penalty)
            except RuntimeError:  # a numerical failure of the solver (e.g. torch.linalg): one lost pair, not the run
                res = None
            if res is None:
                flags = ["solver_error"]
                V, Om, loss, viol, iters, conv, reliable, won = np.full(3, np.nan), np.full(3, np.nan), \
                    float("nan"), float("nan"), 0, False, False, "none"
            else:
                k, jumped = self._select(res, k, ref)
                row = res[k]
                V, Om = np.asarray(row["V"], np.float64), np.asarray(row["Omega"], np.float64)
                loss, viol, iters = float(row["loss"]), float(row["violation_rate"]), int(row["iterations"])
                conv, reliable, won = bool(row["converged"]), bool(row["reliable"]), names[k]
                flags = [f for f in FLAGS if row[f]]
                if jumped:  # every solution left the trust region: keep the reference start
                    flags.append("rotation_jump")
                    V, Om, reliable, won = ref[0] / max(np.linalg.norm(ref[0]), 1e-12), ref[1].copy(), False, ref[2]
        lap("solve")
        refined = False
        if cfg.refine == "patch" and not flags and np.isfinite(V).all() and np.isfinite(Om).all():
            V, Om, refined = self._refine(nf, V, Om, ref, int(f0.index))
        lap("refine")
        scale = self._scale(f0, f1, prior)
        V, scale, Om, policy = self._policy(V, scale, Om, flags, reliable)
        T_rel = discrete_from_velocity(scale * V, Om)[0]
        self.prev = velocity_from_discrete(T_rel[None])
        self.prev = (self.prev[0][0], self.prev[1][0])
        self.prev_reliable = policy == "solved" and reliable
        return PairResult(int(f0.index), int(f1.index), float(f0.timestamp), float(f1.timestamp), V, float(scale),
                          Om, T_rel, loss, viol, iters, conv, reliable, flags, won, policy, len(sample), refined, ms)

    def _refine(self, nf, V, Om, ref, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """(V, Omega, taken) after :func:`nfvo.pose.patchdepth.patch_depth_pose` from the layer's (V, Omega); the
        layer's pose where there are too few pixels or the refined rotation leaves the trust region."""
        from nfvo.pose.cheirality import MIN_PIXELS
        from nfvo.pose.patchdepth import PATCH_FRACTION, grid_patches, patch_depth_pose
        from nfvo.pose.sampling import sample_pixels

        cfg = self.config
        s = sample_pixels(nf, self.work, max_pixels=cfg.refine_pixels, keep=cfg.refine_keep, score=cfg.score,
                          seed=seed)
        if len(s) < MIN_PIXELS:
            return V, Om, False
        r = patch_depth_pose(s.n, s.g, s.xy, grid_patches(s.uv, PATCH_FRACTION * self.work.width), V, Om,
                             sigma=s.sigma)
        limit = cfg.max_rotation_change
        if not (np.isfinite(r.V).all() and np.isfinite(r.Omega).all()) or (
                ref is not None and limit is not None and np.linalg.norm(r.Omega - ref[1]) > np.radians(limit)):
            return V, Om, False
        return r.V, r.Omega, True

    def _select(self, res, k: int, ref) -> tuple[int, bool]:
        """The lowest-loss start whose Omega is within ``max_rotation_change`` of the reference; (index, jumped).

        The cheirality objective alone has spurious near-zero minima at large rotations traded against a lateral
        translation (the two fields look alike in a narrow field of view: on KITTI it prefers ~11 deg/frame of
        yaw with a sideways V to the true forward motion), so a solution may not move far from a good prior.
        """
        limit = self.config.max_rotation_change
        if ref is None or limit is None:
            return k, False
        import torch

        dist = torch.linalg.norm(res.Omega.double() - torch.from_numpy(ref[1])[None], dim=1)
        loss = torch.where(torch.isfinite(res.loss), res.loss.double(), torch.full_like(dist, float("inf")))
        loss = torch.where(dist <= np.radians(limit), loss, torch.full_like(loss, float("inf")))
        if not bool(torch.isfinite(loss).any()):
            return k, True
        return int(torch.argmin(loss)), False

    def _scale(self, f0, f1, prior) -> float:
        cfg = self.config
        if cfg.scale == "none":
            return 1.0
        if cfg.scale == "gt":
            if f0.gt_pose is None or f1.gt_pose is None:
                prev = 0.0 if self.prev is None else float(np.linalg.norm(self.prev[0]))
                return prev if prev > 0 else 1.0
            return float(np.linalg.norm((inverse(f0.gt_pose) @ f1.gt_pose)[:3, 3]))
        return float(np.linalg.norm(prior[0]))

    def _policy(self, V, scale, Om, flags, reliable):
        """The degenerate-pair policy of the module docstring: (V, scale, Omega, policy name)."""
        finite = np.isfinite(V).all() and np.isfinite(Om).all() and np.isfinite(scale)
        if finite and "no_motion" in flags:
            return np.zeros(3), 0.0, np.zeros(3), "static"
        if finite and "pure_rotation" in flags:
            return np.zeros(3), 0.0, Om, "pure-rotation"
        if finite and "rotation_jump" in flags:
            return V, scale, Om, "prior"
        repeat = (not finite or "too_few_pixels" in flags or "bad_start" in flags
                  or (not reliable and self.prev_reliable))
        if repeat:
            if self.prev is None:
                return np.zeros(3), 0.0, np.zeros(3), "repeat-previous"
            t, w = self.prev
            s = float(np.linalg.norm(t))
            return (t / s if s > 0 else np.zeros(3)), s, w.copy(), "repeat-previous"
        return V / np.linalg.norm(V), scale, Om, "solved"


def groundtruth_normal_flow(f0, f1, gray0_work: np.ndarray, camera: Camera, work: Camera):
    """NormalFlow from frame i's depth and the ground-truth relative pose, at the working resolution."""
    import cv2

    from nfvo.flow.infer import DEFAULT_MIN_GRADIENT, NormalFlow
    from nfvo.geometry.warp import flow_from_depth, gradient_direction, image_gradient, project_on_gradient

    if f0.depth is None or f1.depth is None or f0.gt_pose is None or f1.gt_pose is None:
        raise InputError(f"{f0.path}: --flow groundtruth needs depth and ground-truth poses for every frame")
    size = (work.width, work.height)
    d0, d1 = (d if d.shape[::-1] == size else cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
              for d in (f0.depth, f1.depth))
    flow, valid = flow_from_depth(d0, inverse(f0.gt_pose) @ f1.gt_pose, work, d1)
    g, mag = gradient_direction(image_gradient(gray0_work))
    mask = valid & (mag >= DEFAULT_MIN_GRADIENT)
    n = project_on_gradient(flow, g, mask)
    return NormalFlow(n, g, mag, mask, None, None, "groundtruth", flow)


# ----------------------------------------------------------------------------------------------- chaining


def chain(T_rels: Iterable[np.ndarray], T0: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world poses (N+1, 4, 4) from N relative poses ``T_wc(i)^-1 T_wc(i+1)``, starting at T0 (identity)."""
    poses = [np.eye(4) if T0 is None else np.asarray(T0, np.float64)]
    for T in T_rels:
        poses.append(poses[-1] @ T)
    return np.stack(poses)


def tum_line(timestamp: float, T_wc: np.ndarray) -> str:
    """One TUM line ``t tx ty tz qx qy qz qw`` formatted exactly as :func:`nfvo.io.trajectory.write_trajectory`."""
    q = matrix_to_quat(T_wc[None, :3, :3])[0]
    values = [*T_wc[:3, 3], *q]
    return f"{timestamp:.9f} " + " ".join(repr(float(v)) for v in values) + "\n"


TUM_HEADER = "# timestamp tx ty tz qx qy qz qw\n"


@dataclass
class TrackSummary:
    """What a run did. stage_ms: mean milliseconds per pair of each stage; counts of flags, policies, inits;
    refined: pairs whose patch-depth refinement was taken."""

    out: str
    frames: int
    pairs: int
    wall_s: float
    fps: float
    stage_ms: dict
    flags: dict
    policies: dict
    inits: dict
    flow: str
    resumed_from: int = 0
    work_size: tuple[int, int] = (0, 0)
    refined: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _partial_paths(out: Path) -> tuple[Path, Path]:
    return out.with_name(out.name + ".partial"), out.with_name(out.name + ".partial.state.json")


def _write_state(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(state))
    os.replace(tmp, path)


def _read_resume(out: Path, partial: Path, state_path: Path, fingerprint: str, n_frames: int):
    """(state or None, complete) of a previous run for --resume."""
    if state_path.is_file() and partial.is_file():
        try:
            state = json.loads(state_path.read_text())
        except (OSError, ValueError):
            raise InputError(f"{state_path}: unreadable resume state; delete it and {partial} to start over") from None
        if state.get("fingerprint") != fingerprint:
            raise InputError(f"{partial}: written with other settings; rerun with the same options or drop --resume")
        return state, False
    if out.is_file():
        lines = [ln for ln in out.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
        if len(lines) == n_frames:
            return None, True
        raise InputError(f"{out}: exists with {len(lines)} of {n_frames} poses and no resume state "
                         f"({state_path.name}); drop --resume to start over")
    return None, False


def track(
    seq,
    out: str | os.PathLike,
    config: TrackConfig | None = None,
    *,
    resume: bool = False,
    on_pair: Callable[[PairResult, int], None] | None = None,
    pairs_out: Callable[[PairResult], None] | None = None,
    estimator: PairEstimator | None = None,
) -> TrackSummary:
    """Run the pipeline over a :class:`~nfvo.io.sequences.Sequence` and write its TUM trajectory to ``out``.

    Args:
        seq: the sequence (any layout); its timestamps become the trajectory's.
        out: TUM file (camera-to-world; the first pose is identity).
        config: :class:`TrackConfig`.
        resume: continue a killed run from ``out.partial`` (see the module docstring).
        on_pair: callback(pair, frames_done) after each pair (progress).
        pairs_out: callback(pair) receiving every pair (``nfvo pose`` writes them as CSV).
        estimator: a fresh :class:`PairEstimator` for ``seq.camera`` and ``config`` (built here when None).
    Returns:
        :class:`TrackSummary`.
    """
    config = config or TrackConfig()
    out = Path(out)
    partial, state_path = _partial_paths(out)
    n_frames = len(seq)
    if n_frames < 2:
        raise InputError(f"{seq.path}: {n_frames} frame selected; tracking needs at least 2")
    fp = hashlib.sha1(f"{config.fingerprint()} {seq.path} {list(seq.frame_indices[:3])} {n_frames}".encode())
    fingerprint = fp.hexdigest()[:16]
    state, complete = _read_resume(out, partial, state_path, fingerprint, n_frames) if resume else (None, False)
    est = estimator if estimator is not None else PairEstimator(seq.camera, config)
    summary = TrackSummary(str(out), n_frames, 0, 0.0, 0.0, {}, {}, {}, {}, est.flow_method,
                           work_size=(est.work.width, est.work.height))
    if complete:
        summary.resumed_from = n_frames
        return summary
    flags, policies, inits = Counter(), Counter(), Counter()
    refined = 0
    stage_ms: dict = {}
    T = np.eye(4)
    done = 0  # poses written
    last_index = -1
    if state is not None:
        T = np.array(state["T"], np.float64)
        done, last_index = int(state["done"]), int(state["last_index"])
        est.restore(state["estimator"])
        flags.update(state["flags"]), policies.update(state["policies"]), inits.update(state["inits"])
        refined = int(state.get("refined", 0))
        lines = partial.read_text().splitlines(keepends=True)
        partial.write_text("".join(lines[: 1 + done]))  # drop a line written after the last saved state
        summary.resumed_from = done
    out.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    prev = None
    pairs_now = 0
    pool = None
    if config.prefetch:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(1, thread_name_prefix="nfvo-flow")

    def finish(f0, f1, read_ms, future) -> None:
        """Everything after the flow for pair (f0 -> f1): solve, chain, write, bookkeeping."""
        nonlocal T, done, last_index, pairs_now, refined
        ms = {"read": read_ms}
        nf = None
        if future is not None:
            t = time.perf_counter()
            nf, ms["flow"] = future.result()
            ms["flow_wait"] = 1e3 * (time.perf_counter() - t)
        pair = est(f0, f1, ms, nf=nf)
        T = T @ pair.T_rel
        t0 = time.perf_counter()
        fh.write(tum_line(f1.timestamp, T))
        fh.flush()
        done += 1
        last_index = f1.index
        flags.update(pair.flags), policies.update([pair.policy]), inits.update([pair.init])
        refined += pair.refined
        _write_state(state_path, {"fingerprint": fingerprint, "T": T.tolist(), "done": done,
                                  "last_index": last_index, "estimator": est.state(),
                                  "flags": flags, "policies": policies, "inits": inits, "refined": refined})
        if pairs_out is not None:
            pairs_out(pair)
        ms["write"] = 1e3 * (time.perf_counter() - t0)
        for k, v in ms.items():
            stage_ms[k] = stage_ms.get(k, 0.0) + v
        pairs_now += 1
        if on_pair is not None:
            on_pair(pair, done)

    try:
        with open(partial, "a" if state is not None else "w") as fh:
            if state is None:
                fh.write(TUM_HEADER)
            frames: Iterator = seq.frames(depth=est.flow_method == "groundtruth")
            pending = None  # (f0, f1, read_ms, future) of the pair whose flow is being computed
            clock = time.perf_counter()
            for frame in frames:
                read_ms = 1e3 * (time.perf_counter() - clock)
                if prev is not None and (prev.gray.shape != frame.gray.shape):
                    raise InputError(f"{frame.path}: frame size {frame.gray.shape[::-1]} differs from "
                                     f"{prev.gray.shape[::-1]}; all frames must have the same size")
                if frame.index < last_index:
                    clock = time.perf_counter()
                    continue
                if frame.index == last_index or (prev is None and state is None):
                    if state is None and prev is None:
                        fh.write(tum_line(frame.timestamp, T))
                        fh.flush()
                        done = 1
                        last_index = frame.index
                    prev = frame
                    clock = time.perf_counter()
                    continue
                future = pool.submit(est.timed_normal_flow, prev, frame) if pool is not None else None
                if pending is not None:
                    finish(*pending)
                pending = (prev, frame, read_ms, future)
                if pool is None:
                    finish(*pending)
                    pending = None
                prev = frame
                clock = time.perf_counter()
            if pending is not None:
                finish(*pending)
    except BaseException as exc:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        # bad input cannot be resumed: leave nothing behind; an interrupted run keeps OUT.partial for --resume
        if isinstance(exc, NfvoError) or (done <= 1 and state is None):
            for p in (partial, state_path):
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
        raise
    if pool is not None:
        pool.shutdown(wait=True)
    os.replace(partial, out)
    with contextlib.suppress(FileNotFoundError):
        state_path.unlink()
    wall = time.perf_counter() - t_start
    summary.pairs = pairs_now
    summary.wall_s = wall
    summary.fps = pairs_now / wall if wall > 0 else float("nan")
    summary.stage_ms = {k: v / max(pairs_now, 1) for k, v in stage_ms.items()}
    summary.flags, summary.policies, summary.inits = dict(flags), dict(policies), dict(inits)
    summary.refined = refined
    return summary
