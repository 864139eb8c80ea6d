"""The sliding window of ``scale=window``: patches hosted, tracked and observed frame by frame, the window's step
lengths solved together (:func:`nfvo.pose.steps.solve_steps`), and poses handed out as pairs leave it.

Each moving pair hosts up to :data:`HOST_PATCHES` patches (its refinement's best pixels, :data:`PATCH_PIXELS`
per patch). A patch's centre is carried into the next frame by the flow estimator's own optical flow, and the
pixels around it are observed in every later pair's normal flow while it stays in the image (at most
:data:`MAX_PATCH_AGE` frames, until the camera has come :data:`APPROACH_LIMIT` of its depth nearer). A patch's
depth is solved while its host pair is in the window; when the host leaves, its 3D point is frozen and keeps
measuring the steps of the pairs that still see it, which is what carries the scale from one window to the
next.

Gauge and degenerate stretches: the first moving pair's step is the frontend's (PoseNet's with ``--posenet``,
otherwise 1). A pair that shares no patch with a pair of known step (after a stop longer than the patches
live, a textureless stretch, a failed pair) cannot be measured against the trajectory: its step is re-anchored
to the median of the last :data:`REFERENCE_STEPS` measured steps and the pose is flagged ``scale_reset``.
Static and pure-rotation pairs have no step, and neither has a pair whose flow a pure rotation explains as
well as a translation does (:func:`nfvo.pose.steps.translation_evidence`; a hand-held turn on the spot, which
the frontend solves with a spurious translation): the patches in view keep their points, so the scale survives
the turn where they stay in view. A guessed pair (``prior``, ``repeat-previous``) repeats the
previous step; the flow still carries the patches through it where the layer's solve was only unreliable (their
points move with the guessed motion: ending them would force a re-anchored step, which after a near-stop is too
long), and every patch ends where nothing could be measured (no usable pixels, a solver failure).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nfvo.geometry.lie import so3_exp
from nfvo.geometry.motion import discrete_from_velocity, gradient_rows
from nfvo.pipeline.pair import FramePose, PairResult
from nfvo.pose.steps import (
    LOG_D_LIMIT,
    TURN_EVIDENCE,
    StepPrior,
    StepRows,
    host_inverse_depth,
    scan_step,
    solve_steps,
    translation_evidence,
)

HOST_PATCHES = 48  # patches a moving pair hosts
PATCH_PIXELS = 6  # pixels observed per patch
MIN_PATCH_PIXELS = 3  # fewer valid pixels: no observation of the patch in that pair
MAX_PATCH_AGE = 60  # frames a patch is tracked at most (chained flow drifts)
# a patch ends once the camera has come this fraction of its depth nearer since its host frame: on a forward drive
# the steps measured through older patches come out short with estimated flow (a limit of 1: -12 % over 100 frames
# of the rendered drive, 0.15: within +-6 %; exact flow holds either way). Only the approach counts: limiting the
# path travelled instead (backward and sideways steps too) gave the same suite but let a P000 ping-pong video's
# scale grow x24 over 750 frames (x3 with this). Chosen on the suite among 0.05-1.
APPROACH_LIMIT = 0.15
ROTATION_NOISE = np.radians(0.05)  # rad/frame: how far a solved rotation is taken to be off (see _host)
MIN_PARALLAX = 3.0  # expected errors of translational normal flow a patch needs at its host to be hosted
MAX_ALIVE = 240  # patches tracked at once (the oldest end first): the solve's cost grows with them
BORDER = 4  # px: observed pixels stay this far inside the image
CULL_RMS = 3.0  # expected errors: a patch whose rows the solve leaves worse than this ends
# log-step change per frame that the smoothness prior calls one sigma; it decides only where the rows do not:
# 0.1, 0.25 and 2 moved no ATE of the suite by more than 1 %
SMOOTH_SIGMA = 0.5
MOVING = ("solved",)  # policies whose motion was measured (``prior`` and ``repeat-previous`` are guesses)
STILL = ("static", "pure-rotation")  # measured, and without a translation
REFERENCE_STEPS = 5  # measured steps whose median a re-anchored step takes
STEP_SCAN = np.log(np.geomspace(1e-3, 10.0, 16))  # a new step against the last, scanned first (x1.85)

# log_d_unit: a patch's host estimate of log inverse depth at a unit step (log_d = log_d_unit - log step)
# travel: how much nearer the camera has come along its optical axis since the patch's host frame
_PATCH_FIELDS = ("uid", "host", "anchor", "B", "log_d", "log_d_unit", "depth", "travel", "frozen", "solved",
                 "alive", "center", "offsets")


def _empty_patches() -> dict:
    return {"uid": np.zeros(0, np.int64), "host": np.zeros(0, np.int64), "anchor": np.zeros(0, np.int64),
            "B": np.zeros((0, 3)), "log_d": np.zeros(0), "log_d_unit": np.zeros(0), "depth": np.zeros(0),
            "travel": np.zeros(0), "frozen": np.zeros(0, bool),
            "solved": np.zeros(0, bool), "alive": np.zeros(0, bool), "center": np.zeros((0, 2)),
            "offsets": np.zeros((0, PATCH_PIXELS, 2))}


@dataclasses.dataclass
class _Pair:
    """A pair in the window: the frontend's result, its log step and status."""

    serial: int
    pair: PairResult
    kind: str  # "moving" (step measured), "still" (no step), "repeat" (the previous step, unmeasured)
    log_s: float
    fixed: bool = False
    anchored: bool = False  # its step has been measured against the gauge
    reset: bool = False
    solved: bool = False
    cost: float = float("nan")
    obs: dict = dataclasses.field(default_factory=dict)  # uid, xy, g, n, inv_sigma (one row per pixel)

    @property
    def R(self) -> np.ndarray:
        """(3, 3) the pair's rotation exp(Omega) (the frontend's Omega, rad/frame, camera frame t)."""
        return so3_exp(self.pair.Omega[None])[0]

    @property
    def V(self) -> np.ndarray:
        """(3,) the frontend's unit direction, camera frame t (zero for a still pair)."""
        return np.zeros(3) if self.kind == "still" else self.pair.V

    @property
    def approach(self) -> float:
        """How much nearer the pair brings the camera to what lies ahead, along camera t's optical axis
        (trajectory units): the step's +z part; a still, backward or sideways step brings none."""
        return 0.0 if self.kind == "still" else float(np.exp(self.log_s)) * max(float(self.V[2]), 0.0)

    def to_state(self) -> dict:
        d = dataclasses.asdict(self)
        d["pair"] = self.pair.to_state()
        d["obs"] = {k: v.tolist() for k, v in self.obs.items()}
        return d

    @classmethod
    def from_state(cls, d: dict) -> _Pair:
        obs = {k: np.array(v, np.int64 if k == "uid" else np.float64) for k, v in d["obs"].items()}
        return cls(**{**d, "pair": PairResult.from_state(d["pair"]), "obs": obs})


class WindowBackend:
    """Step lengths of the last ``config.window`` frames solved together (see the module docstring)."""

    def __init__(self, config, work_camera):
        self.config, self.work = config, work_camera
        self.size = config.window
        self.lag = self.size - 2  # pairs a pose waits for before it is final
        self.T = np.eye(4)  # pose of the oldest frame in the window
        self.pairs: list[_Pair] = []
        self.patches = _empty_patches()
        self.serial = 0
        self.next_uid = 0
        self.recent: list[float] = []  # log steps of the last measured pairs that left the window

    # --- the backend interface ---------------------------------------------------------------------
    def start(self, index: int, timestamp: float) -> FramePose:
        self.T = np.eye(4)
        return FramePose(index, timestamp, self.T.copy(), None, {})

    def push(self, pair: PairResult, evidence) -> list[FramePose]:
        nf, sample = evidence.nf, evidence.fine
        rec = self._admit(pair)
        grid = _Sampler(nf, self.work)
        if rec.kind == "repeat" and rec.pair.failed:  # nothing measured: the flow that tracks patches is suspect too
            self.patches["alive"][:] = False
        elif rec.kind == "moving":
            self._observe(rec, grid)
            measured = self._start_step(rec)
            translates = self._host(rec, grid, sample)
            if translates is False or (translates is None and not measured):
                self._stand(rec)
        self._track(nf, rec.approach)
        self.pairs.append(rec)
        self._solve()
        out = []
        while len(self.pairs) >= self.size - 1:
            out.append(self._leave())
        return out

    def flush(self) -> list[FramePose]:
        return [self._leave() for _ in range(len(self.pairs))]

    def state(self) -> dict:
        return {"T": self.T.tolist(), "pairs": [p.to_state() for p in self.pairs],
                "patches": {k: v.tolist() for k, v in self.patches.items()}, "serial": self.serial,
                "next_uid": self.next_uid, "recent": self.recent}

    def restore(self, state: dict) -> None:
        self.T = np.array(state["T"], np.float64)
        self.pairs = [_Pair.from_state(p) for p in state["pairs"]]
        empty = _empty_patches()
        self.patches = {k: np.array(v, empty[k].dtype).reshape((-1, *empty[k].shape[1:]))
                        for k, v in state["patches"].items()}
        self.serial, self.next_uid, self.recent = state["serial"], state["next_uid"], list(state["recent"])

    # --- steps of one push ------------------------------------------------------------------------
    def _admit(self, pair: PairResult) -> _Pair:
        translates = np.linalg.norm(pair.V) > 0 and pair.scale > 0
        if pair.policy in MOVING or pair.policy in STILL:
            kind = "moving" if translates and pair.policy in MOVING else "still"
        else:
            kind = "repeat"  # a guessed motion (``prior``, ``repeat-previous``), with or without a translation
        # a moving pair starts at the previous step (its scan looks around it); a guessed one repeats it (the
        # frontend's constant velocity)
        previous = next((p.log_s for p in reversed(self.pairs) if np.isfinite(p.log_s)),
                        self.recent[-1] if self.recent else None)
        log_s = float("-inf") if kind == "still" or not translates else (
            previous if previous is not None else float(np.log(pair.scale)))
        rec = _Pair(self.serial, pair, kind, log_s, fixed=kind != "moving")
        self.serial += 1
        return rec

    def _reference(self, upto: int) -> float | None:
        """The log step a re-anchored or guessed pair takes: the median of the last REFERENCE_STEPS measured
        steps before window position ``upto`` (one wrong pair, e.g. into a blank frame, does not set it)."""
        measured = [p.log_s for p in self.pairs[:upto] if p.kind == "moving" and p.anchored and not p.reset]
        last = (self.recent + measured)[-REFERENCE_STEPS:]
        return float(np.median(last)) if last else None

    def _observe(self, rec: _Pair, grid) -> None:
        """Rows of the alive patches in this pair's normal flow, at their tracked positions."""
        live = np.flatnonzero(self.patches["alive"])
        pos = self.patches["center"][live, None, :] + self.patches["offsets"][live]
        rec.obs = grid.rows(self.patches["uid"][live], pos)

    def _start_step(self, rec: _Pair) -> bool:
        """This pair's step from the patches it sees whose depths are known (depths fixed), before they are
        solved together: a good start keeps the joint solve in the right basin. False: no such patch."""
        self.pairs.append(rec)
        try:
            rows, idx = self._rows(only_last=True)
            if rows is None:
                return False
            free_s = np.zeros(len(self.pairs), bool)
            free_s[-1] = True
            log_s = np.array([p.log_s if np.isfinite(p.log_s) else 0.0 for p in self.pairs])  # V = 0 where not finite
            log_d = self.patches["log_d"][idx]
            R, V = self._motions()
            log_s[-1] = scan_step(rows, R, V, log_s, log_d, len(log_s) - 1, rec.log_s + STEP_SCAN)
            sol = solve_steps(rows, R, V, log_s, log_d, free_s, np.zeros(len(idx), bool))
            if np.isfinite(sol.log_s[-1]):
                rec.log_s = float(sol.log_s[-1])
            return True
        finally:
            self.pairs.pop()

    def _stand(self, rec: _Pair) -> None:
        """Nothing measures this pair's step and its flow shows no parallax: the camera stands (or only turns)."""
        rec.kind, rec.log_s, rec.obs, rec.fixed = "still", float("-inf"), {}, True
        keep = self.patches["host"] != rec.serial
        self.patches = {k: v[keep] for k, v in self.patches.items()}

    def _host(self, rec: _Pair, grid, s) -> bool | None:
        """New patches at this pair's first frame: its best pixels ``s`` (the frontend's refinement sample),
        grouped on the refinement's patch grid, each with enough parallax to have a depth. Returns whether the
        pair's flow shows a translation (:func:`nfvo.pose.steps.translation_evidence` of its candidate patches at
        least TURN_EVIDENCE; a pair that does not hosts nothing), None where there are no candidates."""
        from nfvo.pose.patchdepth import PATCH_FRACTION, grid_patches

        if s is None or len(s) == 0:
            return None
        label = grid_patches(s.uv, PATCH_FRACTION * self.work.width)
        counts = np.bincount(label)
        order = np.argsort(-counts, kind="stable")
        chosen = order[counts[order] >= MIN_PATCH_PIXELS][:HOST_PATCHES]
        if len(chosen) == 0:
            return None
        offsets = np.full((len(chosen), PATCH_PIXELS, 2), np.nan)
        centers = np.zeros((len(chosen), 2))
        for i, lab in enumerate(chosen):
            uv = s.uv[label == lab][:PATCH_PIXELS].astype(np.float64)
            centers[i] = uv.mean(0)
            offsets[i, : len(uv)] = uv - centers[i]
        index = np.arange(len(chosen))
        rows = grid.rows(index, centers[:, None, :] + offsets)
        if len(rows["uid"]) == 0:
            return None
        if translation_evidence(rows["n"], rows["g"], rows["xy"], rows["inv_sigma"], rows["uid"], len(index),
                                rec.pair.V, rec.pair.Omega) < TURN_EVIDENCE:
            return False
        d_unit, _ = host_inverse_depth(rows["n"], rows["g"], rows["xy"], rows["inv_sigma"], rows["uid"],
                                       len(index), rec.pair.V, rec.pair.Omega, 1.0)  # d at a unit step
        # parallax against the flow's error and the rotation's: a turn measured 0.05 deg/frame off leaves a
        # structured residual that a positive depth would fit as a translation where there is none
        _, b = gradient_rows(rows["g"], rows["xy"])
        sigma_rot = np.hypot(1.0 / rows["inv_sigma"], ROTATION_NOISE * np.linalg.norm(b, axis=1))
        _, parallax = host_inverse_depth(rows["n"], rows["g"], rows["xy"], 1.0 / sigma_rot, rows["uid"], len(index),
                                         rec.pair.V, rec.pair.Omega, 1.0)
        seen = np.bincount(rows["uid"], minlength=len(index)) > 0
        keep = seen & (parallax >= MIN_PARALLAX)
        if not keep.any():
            return True
        uids = np.full(len(index), -1)
        uids[keep] = np.arange(self.next_uid, self.next_uid + int(keep.sum()))
        self.next_uid += int(keep.sum())
        rows = {k: v[keep[rows["uid"]]] for k, v in rows.items()}
        rows["uid"] = uids[rows["uid"]]
        n = int(keep.sum())
        log_d_unit = np.log(d_unit[keep])
        B = np.concatenate([self.work.to_calibrated(centers[keep]), np.ones((n, 1))], 1)
        new = {"uid": uids[keep], "host": np.full(n, rec.serial), "anchor": np.full(n, rec.serial), "B": B,
               "log_d": log_d_unit - rec.log_s, "log_d_unit": log_d_unit,
               "depth": np.exp(rec.log_s - log_d_unit),
               "travel": np.zeros(n), "frozen": np.zeros(n, bool), "solved": np.zeros(n, bool),
               "alive": np.ones(n, bool), "center": centers[keep], "offsets": offsets[keep]}
        self.patches = {k: np.concatenate([self.patches[k], new[k]]) for k in _PATCH_FIELDS}
        rec.obs = {k: np.concatenate([rec.obs[k], rows[k]]) if rec.obs else rows[k] for k in rows}
        return True

    def _track(self, nf, approach: float) -> None:
        """Carry the alive patches' centres into the next frame with the pair's optical flow (the pair brings the
        camera ``approach`` nearer along its optical axis, trajectory units); a patch ends when it leaves the
        image, the camera has come APPROACH_LIMIT of its depth nearer since its host frame, or after MAX_PATCH_AGE
        frames. A standing camera keeps its patches: they carry the scale through a stop."""
        p = self.patches
        p["travel"][p["alive"]] += approach
        live = np.flatnonzero(p["alive"])
        if nf.flow is None:
            p["alive"][:] = False
            return
        H, W = nf.mask.shape
        pos = np.rint(p["center"][live, None, :] + p["offsets"][live])
        inside = np.isfinite(pos).all(-1) & (pos[..., 0] >= 0) & (pos[..., 0] < W) & (pos[..., 1] >= 0) & (
            pos[..., 1] < H)
        cols = np.where(inside, pos[..., 0], 0).astype(np.intp)
        rows = np.where(inside, pos[..., 1], 0).astype(np.intp)
        flow = np.where(inside[..., None], nf.flow[rows, cols], np.nan)
        # the mean over the pixels with a flow (NaN outside the image, or where the flow has none); a patch without
        # any has no step and is lost below (written out: nanmean warns on such a patch)
        seen = np.isfinite(flow).all(-1)
        count = seen.sum(1)[:, None]
        step = np.where(count > 0, np.where(seen[..., None], flow, 0.0).sum(1) / np.maximum(count, 1), np.nan)
        p["center"][live] += np.nan_to_num(step)
        c = p["center"][live]
        lost = ~np.isfinite(step).all(1) | (c[:, 0] < BORDER) | (c[:, 0] > W - 1 - BORDER) | (c[:, 1] < BORDER) | (
            c[:, 1] > H - 1 - BORDER) | (self.serial - p["host"][live] >= MAX_PATCH_AGE) | (
            p["travel"][live] > APPROACH_LIMIT * p["depth"][live])
        p["alive"][live[lost]] = False
        live = np.flatnonzero(p["alive"])
        p["alive"][live[: max(0, len(live) - MAX_ALIVE)]] = False  # uids grow with age: the first are the oldest

    # --- the joint solve ---------------------------------------------------------------------------
    def _motions(self) -> tuple[np.ndarray, np.ndarray]:
        return np.stack([p.R for p in self.pairs]), np.stack([p.V for p in self.pairs])

    def _rows(self, only_last: bool = False):
        """(StepRows, patch-table index of each solve patch) of the window's observations, or (None, None).

        Rows count where they can measure a step: those of frozen patches, and those of patches seen by at
        least two pairs (a depth seen once only restates its own pair's step). only_last: the newest pair's
        rows of the patches whose depths are already known."""
        first, K = self.pairs[0].serial, len(self.pairs)
        use = [k for k, p in enumerate(self.pairs) if p.kind == "moving" and p.obs and len(p.obs["uid"])]
        if only_last:
            use = [k for k in use if k == K - 1]
        if not use:
            return None, None
        uid = np.concatenate([self.pairs[k].obs["uid"] for k in use])
        pair = np.concatenate([np.full(len(self.pairs[k].obs["uid"]), k) for k in use])
        p = self.patches
        if len(p["uid"]) == 0:
            return None, None
        table = np.minimum(np.searchsorted(p["uid"], uid), len(p["uid"]) - 1)
        keep = (p["uid"][table] == uid) & (p["anchor"][table] - first <= pair)
        if only_last:
            keep &= p["frozen"][table] | p["solved"][table]
        else:
            seen = np.zeros((len(p["uid"]), K), bool)
            seen[table[keep], pair[keep]] = True
            keep &= p["frozen"][table] | (seen.sum(1)[table] >= 2)
        if not keep.any():
            return None, None
        idx, patch = np.unique(table[keep], return_inverse=True)
        pair = pair[keep]
        j = p["anchor"][idx] - first
        cat = {k: np.concatenate([self.pairs[m].obs[k] for m in use])[keep] for k in ("xy", "g", "n", "inv_sigma")}
        return StepRows(patch, pair, cat["xy"], cat["g"], cat["n"], cat["inv_sigma"], p["B"][idx], j), idx

    def _solve(self) -> None:
        rows, idx = self._rows()
        if rows is None:
            self._anchor_unlinked(set())
            return
        links, anchored = self._links(rows, idx)
        self._anchor_unlinked(anchored, links)
        K = len(self.pairs)
        free_s = np.array([p.kind == "moving" and not p.fixed for p in self.pairs])
        log_s = np.array([p.log_s if np.isfinite(p.log_s) else 0.0 for p in self.pairs])  # V = 0 where not finite
        free_d = ~self.patches["frozen"][idx]
        moving = [k for k in range(K) if self.pairs[k].kind == "moving"]
        smooth = [StepPrior((a, b), (-1.0, 1.0), 0.0, SMOOTH_SIGMA)
                  for a, b in zip(moving, moving[1:], strict=False) if b == a + 1]
        R, V = self._motions()
        sol = solve_steps(rows, R, V, log_s, self.patches["log_d"][idx], free_s, free_d, priors=smooth)
        for k, p in enumerate(self.pairs):
            if free_s[k]:
                p.log_s, p.solved, p.cost = float(sol.log_s[k]), sol.success, sol.cost
        self.patches["log_d"][idx[free_d]] = sol.log_d[free_d]
        self.patches["depth"][idx[free_d]] = np.exp(-sol.log_d[free_d])
        self.patches["solved"][idx[free_d]] = True
        self._cull(rows, idx, sol.residuals)

    def _cull(self, rows: StepRows, idx: np.ndarray, residuals: np.ndarray) -> None:
        """End the patches the solution does not explain (RMS residual above CULL_RMS expected errors: a track
        that drifted, an occlusion, a moving object), and drop their rows from the window."""
        count = np.bincount(rows.patch, minlength=len(idx))
        rms = np.sqrt(np.bincount(rows.patch, residuals * residuals, len(idx)) / np.maximum(count, 1))
        bad = self.patches["uid"][idx[rms > CULL_RMS]]
        if len(bad) == 0:
            return
        self.patches["alive"][np.isin(self.patches["uid"], bad)] = False
        for p in self.pairs:
            if p.obs:
                keep = ~np.isin(p.obs["uid"], bad)
                p.obs = {k: v[keep] for k, v in p.obs.items()}

    def _links(self, rows: StepRows, idx: np.ndarray):
        """Pairs linked by a free patch seen in both (union-find roots), and the pairs a frozen patch sees."""
        parent = list(range(len(self.pairs)))

        def root(k):
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        frozen = self.patches["frozen"][idx][rows.patch]
        host = rows.anchor[rows.patch]
        for h, t in set(zip(host[~frozen].tolist(), rows.pair[~frozen].tolist(), strict=True)):
            parent[root(t)] = root(h)
        anchored = {root(int(t)) for t in np.unique(rows.pair[frozen])}
        anchored |= {root(k) for k, p in enumerate(self.pairs) if p.kind == "moving" and p.fixed}
        return root, anchored

    def _anchor_unlinked(self, anchored: set, root=None) -> None:
        """Fix the first step of every group of moving pairs that nothing ties to the gauge."""
        root = root or (lambda k: k)
        for k, p in enumerate(self.pairs):
            if p.kind != "moving" or root(k) in anchored:
                continue
            previous = self._reference(k)
            p.fixed = True
            if not p.anchored and previous is not None:
                p.log_s, p.reset = previous, True
            anchored.add(root(k))
        for p in self.pairs:
            if p.kind == "moving":
                p.anchored = True

    def _leave(self) -> FramePose:
        """The oldest pair leaves the window: its pose is final; its patches' points are frozen."""
        rec = self.pairs.pop(0)
        s = float(np.exp(rec.log_s)) if rec.kind != "still" else 0.0  # exp(-inf) = 0: no translation
        T_rel = discrete_from_velocity(s * rec.V, rec.pair.Omega)[0]
        self.T = self.T @ T_rel
        if rec.kind == "moving" and not rec.reset:
            self.recent = [*self.recent, rec.log_s][-REFERENCE_STEPS:]
        self._freeze(rec, s)
        pair = dataclasses.replace(rec.pair, scale=s, T_rel=T_rel)
        info = {"solved": bool(rec.solved or rec.fixed), "cost": rec.cost, "scale_reset": rec.reset,
                "still": rec.kind == "still",
                "rows": 0 if not rec.obs else int(len(rec.obs["uid"]))}
        return FramePose(pair.index1, pair.t1, self.T.copy(), pair, info)

    def _freeze(self, rec: _Pair, s: float) -> None:
        """Points anchored at the leaving pair move to the next pair's frame and stay fixed from now on."""
        p = self.patches
        at = np.flatnonzero(p["anchor"] == rec.serial)
        if rec.kind == "moving":  # a depth never solved keeps its host estimate at the final step
            unsolved = at[~p["solved"][at] & ~p["frozen"][at]]
            p["log_d"][unsolved] = p["log_d_unit"][unsolved] - rec.log_s
        X = p["B"][at] / np.exp(np.clip(p["log_d"][at], -LOG_D_LIMIT, LOG_D_LIMIT))[:, None]
        p["B"][at] = (X - s * rec.V) @ rec.R  # R^T (X - s V), row by row
        p["log_d"][at] = 0.0
        p["frozen"][at] = True
        p["anchor"][at] = rec.serial + 1
        used = np.concatenate([q.obs["uid"] for q in self.pairs if q.obs] or [np.zeros(0, np.int64)])
        keep = (p["alive"] | np.isin(p["uid"], used)) & np.isfinite(p["B"]).all(1) & (p["B"][:, 2] > 0)
        self.patches = {k: v[keep] for k, v in p.items()}


class _Sampler:
    """Normal flow of one pair read at given pixels, in calibrated units (the rows of :class:`StepRows`)."""

    def __init__(self, nf, work):
        self.nf, self.work = nf, work
        self.magnitude = nf.magnitude

    def rows(self, uids: np.ndarray, positions: np.ndarray) -> dict:
        """Rows of patches ``uids`` (P,) at pixel positions (P, M, 2) (column, row; NaN = no pixel): the pixels
        inside the image and the flow's mask, for patches with at least MIN_PATCH_PIXELS of them."""
        from nfvo.pose.sampling import sigma_calibrated, to_calibrated

        nf = self.nf
        H, W = nf.mask.shape
        pos = np.rint(positions)
        ok = np.isfinite(pos).all(-1) & (pos[..., 0] >= BORDER) & (pos[..., 0] < W - BORDER) & (
            pos[..., 1] >= BORDER) & (pos[..., 1] < H - BORDER)
        cols = np.where(ok, pos[..., 0], 0).astype(np.intp)
        rows = np.where(ok, pos[..., 1], 0).astype(np.intp)
        ok &= nf.mask[rows, cols] & np.isfinite(self.magnitude[rows, cols])
        ok &= (ok.sum(1) >= MIN_PATCH_PIXELS)[:, None]
        c, r = cols[ok], rows[ok]
        g_px = nf.g[r, c]
        n, g = to_calibrated(self.magnitude[r, c].astype(np.float64), g_px.astype(np.float64), self.work)
        expected = None if nf.expected_error is None else nf.expected_error[r, c]
        sigma = sigma_calibrated(expected, g_px.astype(np.float64), self.work)
        xy = self.work.to_calibrated(np.stack([c, r], -1).astype(np.float64))
        uid = np.broadcast_to(np.asarray(uids)[:, None], ok.shape)[ok]
        return {"uid": uid.astype(np.int64), "xy": xy, "g": g, "n": n, "inv_sigma": 1.0 / sigma}
