"""The direct keyframe window of ``scale=direct``: poses whose scale comes from the images themselves.

Every frame is aligned photometrically to the latest keyframe with every window point in view of it (DSO's tracker;
:func:`nfvo.pose.direct.align_frame`), started from the previous pose chained with the frontend's motion at the
previous step length, with the frontend's translation direction as a prior where the images agree with it (the
images alone confuse a short step's sideways part with a turn). A frame becomes a keyframe once the latest
keyframe's points have moved :data:`KEYFRAME_PARALLAX` pixels in it by the translation alone (a turn on the spot or
a stop makes none), or once fewer than :data:`MIN_IN_VIEW` of them are in view. A new keyframe hosts points on its
strongest-gradient pixels (:func:`nfvo.pose.direct.select_points`), their inverse depths measured along their
epipolar lines in the window's keyframes where that is precise (DSO's immature-point search,
:func:`nfvo.pose.direct.depth_search.search_inverse_depths`), else started from the window's points seen from
there; then the window (at most :data:`KEYFRAMES` keyframes) is solved by photometric bundle adjustment
(:func:`nfvo.pose.direct.solve_window`: every keyframe's 6-DoF pose and affine brightness, every point's inverse
depth), and its oldest keyframe leaves through marginalisation into a prior that keeps the scale it carried.

Gauge: the first keyframe's pose, and the length of the first keyframe step as the first alignment measured it
(its points' depths are triangulated from the first pair's flow at the frontend's first step: PoseNet's with
``posenet``, else 1); after the first marginalisation the prior holds it. Where the alignment fails (textureless,
blur, nothing in view, a view that no longer matches the keyframe) the frame takes the frontend's motion at the
previous step and is flagged ``scale_reset``; where the keyframe is the cause (:data:`LOST_REASONS`) the frame
becomes the next keyframe. A failed window solve keeps the aligned poses. A keyframe whose points reach no depth
(a turn on the spot onto new ground) starts them at the window's typical depth.

A frame's pose is written once its keyframe has left the window (its final pose), a lag of :data:`KEYFRAMES`
keyframes.
"""

from __future__ import annotations

import base64
import dataclasses

import numpy as np

from nfvo.geometry.camera import working_camera
from nfvo.geometry.lie import inverse
from nfvo.geometry.motion import discrete_from_velocity
from nfvo.pipeline.pair import FramePose, PairResult
from nfvo.pose.direct import (
    AlignOptions,
    DirectOptions,
    DirectWindow,
    Gauge,
    MotionPrior,
    Points,
    Prior,
    align_frame,
    build_pyramid,
    marginalize_frame,
    select_points,
    solve_window,
)
from nfvo.pose.direct.depth_search import search_inverse_depths
from nfvo.pose.direct.residuals import host_rays
from nfvo.pose.patchdepth import patch_information

KEYFRAMES = 5  # keyframes solved together
# the window's images fit in this box (DSO's size), at least the frontend's working size: P000's per-pair direction
# is 12.1 deg at 320x240 and 7.5 at 640x480; KITTI at its full 1241x376 drifts +16.9 %/100 frames, +3.5 at 640x194.
WINDOW_SIZE = (640, 480)
# The pixel lengths below are pixels of the frame shrunk to fit this box (the default working size, where they were
# chosen), whatever the frontend's working size: a larger working box improves the frontend's motions without
# changing how densely the window samples points or how often it makes keyframes (at 640x480 in working pixels,
# 4x the points and twice the keyframes: P000 0-99 ATE 0.023 against 0.011 m, at a third of the frame rate).
PIXEL_BOX = (640, 240)
POINT_BLOCK = 12  # px: one point per block at most (~500 on 320x240)
KEYFRAME_PARALLAX = 8.0  # px: the translational shift of the latest keyframe's points that makes a keyframe
# fraction of the latest keyframe's points in view below which a frame becomes a keyframe: above the alignment's
# own minimum (half its residuals in view), so that a forward drive gets its keyframe before alignment fails
MIN_IN_VIEW = 0.7
# alignment failures after which the frame becomes a keyframe at its predicted pose (with "too few points ..."):
# the keyframe hosts nothing, or its view has changed too much to match (a braking drive; aligning the next frames
# to it again fails again, at the old step)
LOST_REASONS = ("no points", "residual too large")
NEIGHBOURS = 6  # window points whose median inverse depth starts a new point's
MAX_NEIGHBOUR_PX = 24.0  # px: no start from window points farther than this
FLOW_STRIDE = 4  # working px: the grid of the pair's flow triangulated for points the window's do not reach
FLOW_LANDING_PX = 6.0  # px: how near a new point the flow's correspondences must land
MIN_PARALLAX_PX = 3.0  # px: a first-pair pixel needs this much translational flow to get a depth (1: P000 18 deg)
MIN_HOSTED = 100  # points the first keyframe needs; with fewer (a standing camera) the camera only turns
SLOW_PARALLAX_PX = 1.0  # px: the first keyframe's parallax where too few points have MIN_PARALLAX_PX
# a new keyframe's point takes the inverse depth its epipolar search measures where the search's standard
# deviation is at most this fraction of it (chosen on KITTI before the check below: 0.1 drifted +13.7 %/100
# frames, 0.05 +0.2; with the check 0.05, 0.1 and 0.2 all drift +12-17); the search covers 0 .. SEARCH_RANGE
# times the window's 98th-percentile inverse depth
SEARCH_MAX_REL_STD = 0.05
SEARCH_RANGE = 2.0
# ... and is dropped where other keyframes' searches measure the point too but none agrees with it to this many
# standard deviations (on P000 with its depth maps 87 % of such contradicted depths were off by over 20 %, 3 % of
# the confirmed ones; unchecked, a long drive's searched depths were mostly too near, up to 26 times)
SEARCH_AGREE = 3.0
LEVELS = 3  # pyramid levels of the alignment (at 640x480 a fourth cost P000's direction 7.5 -> 7.9 deg)
# the window's solve: level 0 only, at most 6 LM iterations, as DSO's backend (three levels of 10 drifted KITTI's
# scale +22.7 %/100 frames, this +3.5, in half the time); a final RMS up to 20 grey levels still counts (KITTI's
# frames leave 9-13 at 1 m per frame: 8 failed every solve there, 20 none)
SOLVE = DirectOptions(levels=1, max_iterations=6, max_rms=20.0)
# a frame's alignment to the latest keyframe (stopping at a relative energy decrease of 1e-4 instead of 1e-7 saved
# 40 % of its samplings on KITTI, but a standing camera then jittered by 0.09 of a moving step). It fails where it
# turns the frontend's rotation by more than MAX_ROTATION_CORRECTION degrees: unbounded, the suite's corrections that
# brought the rotation nearer the truth reach 2.0 deg (TUM, from a frontend error of 2.3), and those of 2.9 deg and
# more (up to 97, on the hand-held render's new keyframes after its turn) are wrong minima that pass every other
# test (benchmarks/alignment_corrections.py --unbounded)
MAX_ROTATION_CORRECTION = 3.0
# A frame's alignment takes the frontend's refined translation direction of its pair as a prior, with the
# refinement's information (the rotation left free) divided by this squared: on the renders whose frontend is sound
# (drone, stop-and-go) its direction errors are 3.2-3.8 times the information's standard deviation (P000 and the
# hand-held render 13-16 times: there the alignment's gate leaves most of the priors out). Without it, pairs of
# slow frames lost their direction to the alignment's translation-rotation ambiguity: on stop-and-go the pairs
# between two aligned frames had 0.37 deg against the frontend's 0.16.
FRONTEND_INFLATION = 3.5
ALIGN = AlignOptions(levels=LEVELS, max_rotation_correction=MAX_ROTATION_CORRECTION)


def _encode(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, np.float32)
    return {"shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}


def _decode(d: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(d["data"]), np.float32).reshape(d["shape"]).copy()


def triangulate(uv0: np.ndarray, flow: np.ndarray, T_rel: np.ndarray, camera,
                min_parallax_px: float = MIN_PARALLAX_PX) -> np.ndarray:
    """Inverse depths (N,) in camera 0 (1 / trajectory units; NaN where the translation moves the pixel less than
    ``min_parallax_px`` or the point falls behind) of pixels uv0 (N, 2) of frame 0 moved by their optical flow (N, 2)
    px into frame 1, with ``T_rel`` (4, 4) the pose of camera 1 in camera 0."""
    p0 = host_rays(camera, uv0)
    x1 = camera.to_calibrated(uv0 + flow)
    R, t = T_rel[:3, :3], T_rel[:3, 3]
    a, b = p0 @ R, np.broadcast_to(R.T @ t, p0.shape)  # X1 = Z a - b
    c = a[:, :2] - x1 * a[:, 2:]
    d = b[:, :2] - x1 * b[:, 2:]
    cc = (c * c).sum(1)
    Z = (c * d).sum(1) / np.maximum(cc, 1e-300)
    # c is the pixel's displacement left after the rotation (calibrated): its parallax
    ok = (np.sqrt(cc) * camera.fx >= min_parallax_px) & (Z > 0) & np.isfinite(Z)
    return np.where(ok, 1.0 / np.where(ok, Z, 1.0), np.nan)


@dataclasses.dataclass
class _Pending:
    """A frame whose pose waits for its keyframe's: the pair that ends there, the keyframe's frame index, the
    frame's pose in the keyframe's camera (4, 4) and the backend's diagnostics of the pair."""

    pair: object
    keyframe: int
    T_kf: np.ndarray
    info: dict


@dataclasses.dataclass
class _Keyframe:
    index: int  # the frame's position in the sequence
    gray: np.ndarray  # the frame at the window's size, as recorded
    pyramid: object  # its images (level 0: the frame smoothed, build_pyramid)


class DirectBackend:
    """The keyframe window of the module docstring; the backend interface of :mod:`nfvo.pipeline.backend`."""

    lag = KEYFRAMES  # a pose waits for its keyframe to leave the window (checkpoints: at most every few seconds)

    def __init__(self, config, camera, work_camera):
        self.config, self.work = config, work_camera
        self.camera = working_camera(camera, *WINDOW_SIZE)
        if self.camera.width < work_camera.width:
            self.camera = work_camera
        self.px = self.camera.width / working_camera(camera, *PIXEL_BOX).width  # window pixels per PIXEL_BOX pixel
        self.block = max(1, int(round(POINT_BLOCK * self.px)))
        self._reset(np.eye(4))

    def _image(self, gray: np.ndarray) -> np.ndarray:
        """A frame (input size) at the window's size."""
        if gray.shape == (self.camera.height, self.camera.width):
            return gray
        import cv2

        return cv2.resize(gray, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)

    def _to_window(self, uv: np.ndarray) -> np.ndarray:
        """Working-size pixels (N, 2) as the window's pixels."""
        return self.camera.to_pixels(self.work.to_calibrated(uv))

    def _reset(self, T: np.ndarray) -> None:
        self.keyframes: list[_Keyframe] = []
        self.poses = np.zeros((0, 4, 4))  # T_wc of each keyframe
        self.affine = np.zeros((0, 2))
        self.points = Points(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
        self.prior: Prior | None = None
        self.gauge_step: float | None = None  # the first keyframe step's length, until a prior holds it
        self.T, self.moving_step, self.a_last = T, None, np.zeros(2)
        self.T_out = T  # the last pose handed out
        self.pending: list[_Pending] = []  # frames whose pose waits for their keyframe's final one
        self.final: dict[int, np.ndarray] = {}  # final T_wc of keyframes that left, by frame index
        self._ref_key, self._ref = None, None

    # --- the backend interface ---------------------------------------------------------------------
    def start(self, index: int, timestamp: float) -> FramePose:
        self._reset(np.eye(4))  # the first frame: identity
        return FramePose(index, timestamp, self.T.copy(), None, {})

    def push(self, pair, evidence) -> list[FramePose]:
        """The pose of the pair's second frame, from its images (``evidence.image0``/``image1``)."""
        if not self.keyframes and not self._first_keyframe(pair, evidence):
            return [self._turn_only(pair)]
        step = self.moving_step if self.moving_step is not None else pair.scale
        if pair.policy in ("static", "pure-rotation"):
            step = 0.0
        predicted = self.T @ discrete_from_velocity(step * pair.V, pair.Omega)[0]
        gray = self._image(evidence.image1)
        target = build_pyramid(gray, self.camera, LEVELS)
        kf = len(self.keyframes) - 1
        uv_ref, rho_ref = self._reference(kf)
        res = align_frame(self.keyframes[kf].pyramid, uv_ref, rho_ref, self.poses[kf], self.affine[kf], target,
                          predicted, self.a_last, ALIGN, self._motion_prior(pair, evidence))
        T1, a1 = (res.T_wc, res.affine) if res.success else (predicted, self.a_last)
        info = {"solved": bool(res.success), "cost": float(res.rms), "scale_reset": not res.success,
                "keyframe": False}
        # the keyframe is out of view, hosts nothing or no longer matches: a new one starts afresh from the guess
        lost = not res.success and (res.reason in LOST_REASONS or res.reason.startswith("too few points"))
        if lost or (res.success and self._needs_keyframe(kf, T1)):
            T1, a1, solved = self._add_keyframe(pair.index1, evidence, gray, target, T1, a1)
            info.update(keyframe=True, solved=solved)
        moved = float(np.linalg.norm(T1[:3, 3] - self.T[:3, 3]))
        self.T, self.a_last = T1, a1
        if pair.policy == "solved" and moved > 0:  # the guess of the next pair's step: a stop does not end it
            self.moving_step = moved
        ref = len(self.keyframes) - 1
        self.pending.append(_Pending(pair, self.keyframes[ref].index, inverse(self.poses[ref]) @ T1, info))
        return self._release()

    def _motion_prior(self, pair, evidence) -> MotionPrior | None:
        """The frontend's refined direction of the pair as a prior of its alignment, its information divided by
        FRONTEND_INFLATION squared (None where the pair was not refined or has no translation)."""
        if not (pair.refined and pair.policy == "solved" and evidence.fine is not None):
            return None
        s = evidence.fine
        info = patch_information(s.n, s.g, s.xy, evidence.patches, pair.V, pair.Omega, sigma=s.sigma)
        if info is None or not np.isfinite(info).all():
            return None
        try:
            direction = np.linalg.inv(np.linalg.inv(info)[:2, :2])  # the rotation left free
        except np.linalg.LinAlgError:
            return None
        return MotionPrior(self.T, pair.V, direction / FRONTEND_INFLATION**2)

    def flush(self) -> list[FramePose]:
        for k, f in enumerate(self.keyframes):
            self.final[f.index] = self.poses[k].copy()
        return self._release()

    def _release(self) -> list[FramePose]:
        """The pending frames whose keyframe has left the window, at its final pose, in order."""
        out = []
        while self.pending and self.pending[0].keyframe in self.final:
            p = self.pending.pop(0)
            out.append(self._frame_pose(p.pair, self.final[p.keyframe] @ p.T_kf, p.info))
        self.final = {k: v for k, v in self.final.items() if any(p.keyframe == k for p in self.pending)}
        return out

    def _frame_pose(self, pair, T: np.ndarray, info: dict) -> FramePose:
        """The final pose T (4, 4) of the pair's second frame, the pair's step and T_rel from the pose before."""
        T_rel = inverse(self.T_out) @ T
        self.T_out = T
        out = dataclasses.replace(pair, scale=float(np.linalg.norm(T_rel[:3, 3])), T_rel=T_rel)
        return FramePose(pair.index1, pair.t1, T.copy(), out, info)

    # --- keyframes --------------------------------------------------------------------------------
    def _turn_only(self, pair) -> FramePose:
        """Before the first keyframe: the frontend's rotation, no translation (nothing measures one yet)."""
        self.T = self.T @ discrete_from_velocity(np.zeros(3), pair.Omega)[0]
        info = {"solved": False, "cost": float("nan"), "scale_reset": True, "keyframe": False}
        return self._frame_pose(pair, self.T, info)

    def _first_keyframe(self, pair, evidence) -> bool:
        """The pair's first frame as the first keyframe, its points' depths triangulated from the pair's flow at
        the frontend's step; False (no keyframe) where fewer than MIN_HOSTED points have the parallax."""
        gray = self._image(evidence.image0)
        uv = select_points(gray, block=self.block)
        rho = np.full(len(uv), np.nan)
        flow = evidence.nf.flow
        if flow is not None and len(uv) and pair.scale > 0 and np.linalg.norm(pair.V) > 0:
            T_rel = discrete_from_velocity(pair.scale * pair.V, pair.Omega)[0]
            # each point's working pixel and its flow, as the window's pixels
            uw = np.clip(np.rint(self.work.to_pixels(self.camera.to_calibrated(uv))).astype(int), 0,
                         [self.work.width - 1, self.work.height - 1])
            start = self._to_window(uw.astype(np.float64))
            end = self._to_window(uw + flow[uw[:, 1], uw[:, 0]].astype(np.float64))
            rho = triangulate(start, end - start, T_rel, self.camera, MIN_PARALLAX_PX * self.px)
            if np.isfinite(rho).sum() < MIN_HOSTED:  # a slow camera: the points it does move, for the window to refine
                rho = triangulate(start, end - start, T_rel, self.camera, SLOW_PARALLAX_PX * self.px)
        keep = np.isfinite(rho)
        if keep.sum() < MIN_HOSTED or pair.policy != "solved":
            return False
        self.keyframes = [_Keyframe(pair.index0, gray, build_pyramid(gray, self.camera, LEVELS))]
        self.poses, self.affine = self.T[None].copy(), np.zeros((1, 2))
        self.points = Points(np.zeros(int(keep.sum()), np.int64), uv[keep], rho[keep])
        return True

    def _points_in(self, T_wc: np.ndarray) -> np.ndarray:
        """Every window point (N, 3) in the camera of pose T_wc (4, 4), trajectory units."""
        rays = host_rays(self.camera, self.points.uv)
        X_w = np.einsum("nij,nj->ni", self.poses[self.points.host, :3, :3], rays / self.points.inv_depth[:, None])
        X_w += self.poses[self.points.host, :3, 3]
        return (X_w - T_wc[:3, 3]) @ T_wc[:3, :3]

    def _reference(self, kf: int) -> tuple[np.ndarray, np.ndarray]:
        """The points a frame is aligned to, as DSO's tracker: every window point seen from keyframe ``kf`` inside
        its image, as pixels (N, 2) and inverse depths (N,) there (kf's own at their host pixels), with kf's
        intensities. Depths that several keyframes have refined hold the alignment's scale better than the new
        keyframe's starts alone."""
        if self._ref_key != self.keyframes[kf].index:  # the window changes only when a keyframe is added
            own = self.points.host == kf
            X = self._points_in(self.poses[kf])  # kf's own come out at their host pixels: kept as they are
            ahead = X[:, 2] > 0
            other = ahead & ~own
            uv = self.points.uv.copy()
            uv[other] = self.camera.to_pixels(X[other, :2] / X[other, 2:])
            # where kf's image can be sampled bilinearly (pixel centres 0 .. W-1); _needs_keyframe's "in view" is
            # the image's extent, up to W
            inside = ahead & (uv[:, 0] >= 0) & (uv[:, 0] <= self.camera.width - 1) & (uv[:, 1] >= 0) & (
                uv[:, 1] <= self.camera.height - 1)
            keep = own | inside
            rho = np.where(own, self.points.inv_depth, 1.0 / np.where(ahead, X[:, 2], 1.0))
            self._ref_key, self._ref = self.keyframes[kf].index, (uv[keep], rho[keep])
        return self._ref

    def _needs_keyframe(self, kf: int, T1: np.ndarray) -> bool:
        """Whether the latest keyframe's points have moved KEYFRAME_PARALLAX px by the translation to T1, or
        fewer than MIN_IN_VIEW of them are in view."""
        own = self.points.host == kf
        if not own.any():
            return True
        T = inverse(T1) @ self.poses[kf]  # keyframe camera -> new camera
        rays = host_rays(self.camera, self.points.uv[own])
        X = rays / self.points.inv_depth[own, None]
        turned = rays @ T[:3, :3].T  # where the points would be with the rotation alone (at infinity)
        moved = X @ T[:3, :3].T + T[:3, 3]
        ahead = moved[:, 2] > 0
        if ahead.mean() < MIN_IN_VIEW:
            return True
        uv_t = self.camera.to_pixels(turned[ahead, :2] / turned[ahead, 2:])
        uv_m = self.camera.to_pixels(moved[ahead, :2] / moved[ahead, 2:])
        inside = (uv_m[:, 0] >= 0) & (uv_m[:, 0] < self.camera.width) & (uv_m[:, 1] >= 0) & (
            uv_m[:, 1] < self.camera.height)
        if inside.sum() < MIN_IN_VIEW * own.sum():
            return True
        return float(np.median(np.linalg.norm(uv_m - uv_t, axis=1))) > KEYFRAME_PARALLAX * self.px

    def _start_depths(self, uv: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
        """Inverse depths (N,) in the new keyframe at pixels uv (N, 2): the median of the nearest window points
        seen from there (NaN where none is within MAX_NEIGHBOUR_PX)."""
        from scipy.spatial import cKDTree

        X = self._points_in(T_wc)
        ahead = X[:, 2] > 0
        if ahead.sum() < NEIGHBOURS:
            return np.full(len(uv), np.nan)
        seen = self.camera.to_pixels(X[ahead, :2] / X[ahead, 2:])
        dist, idx = cKDTree(seen).query(uv, k=NEIGHBOURS)
        rho = 1.0 / X[ahead, 2]
        return np.where(dist.max(1) <= MAX_NEIGHBOUR_PX * self.px, np.median(rho[idx], axis=1), np.nan)

    def _flow_depths(self, uv: np.ndarray, evidence, T1: np.ndarray) -> np.ndarray:
        """Inverse depths (N,) in the new keyframe at pixels uv (N, 2) from the pair that ends there: its flow's
        correspondences triangulated with the pair's motion (the previous pose to T1), each new pixel taking the
        median of those landing within FLOW_LANDING_PX of it (NaN where none does)."""
        from scipy.spatial import cKDTree

        flow = evidence.nf.flow
        if flow is None or len(uv) == 0:
            return np.full(len(uv), np.nan)
        grid = self.work.pixel_grid()[::FLOW_STRIDE, ::FLOW_STRIDE].reshape(-1, 2).astype(np.float64)
        f = flow[::FLOW_STRIDE, ::FLOW_STRIDE].reshape(-1, 2).astype(np.float64)
        ok = np.isfinite(f).all(1)
        grid, f = grid[ok], f[ok]
        T_rel = inverse(self.T) @ T1
        rho0 = triangulate(grid, f, T_rel, self.work)
        ok = np.isfinite(rho0)
        if ok.sum() < NEIGHBOURS:
            return np.full(len(uv), np.nan)
        X0 = host_rays(self.work, grid[ok]) / rho0[ok, None]
        Z1 = ((X0 - T_rel[:3, 3]) @ T_rel[:3, :3])[:, 2]
        ahead = Z1 > 0
        if ahead.sum() < NEIGHBOURS:
            return np.full(len(uv), np.nan)
        dist, idx = cKDTree(self._to_window((grid[ok] + f[ok])[ahead])).query(uv, k=NEIGHBOURS)
        return np.where(dist.max(1) <= FLOW_LANDING_PX * self.px, np.median(1.0 / Z1[ahead][idx], axis=1), np.nan)

    def _searched_depths(self, pyramid, uv: np.ndarray, T1: np.ndarray, a1: np.ndarray) -> np.ndarray:
        """Inverse depths (N,) of the new keyframe's pixels uv (N, 2) at pose T1 (4, 4, T_wc) with affine a1 (2,),
        measured along their epipolar lines in the window's keyframes (:func:`search_inverse_depths`), each from
        the keyframe that measures it most precisely; NaN where none measures it to SEARCH_MAX_REL_STD, and where
        other keyframes' searches measure it but none agrees with it to SEARCH_AGREE standard deviations (a point
        only one keyframe measures keeps that measure)."""
        rho_pos = self.points.inv_depth[self.points.inv_depth > 0]
        if not len(rho_pos):
            return np.full(len(uv), np.nan)
        rho_max = SEARCH_RANGE * float(np.percentile(rho_pos, 98))
        found = [search_inverse_depths(pyramid, uv, T1, a1, f.pyramid, self.poses[k], self.affine[k], rho_max)
                 for k, f in enumerate(self.keyframes)]
        rho = np.array([s.inv_depth for s in found])  # (keyframes, N)
        std = np.array([s.std for s in found])
        best = std.argmin(0)
        cols = np.arange(len(uv))
        out, out_std = rho[best, cols], std[best, cols]
        others = np.arange(len(found))[:, None] != best[None]
        agree = others & (np.abs(rho - out) <= SEARCH_AGREE * np.hypot(std, out_std))
        contradicted = (others & np.isfinite(rho)).any(0) & ~agree.any(0)
        out = np.where(contradicted, np.nan, out)
        return np.where(out_std <= SEARCH_MAX_REL_STD * out, out, np.nan)

    def _add_keyframe(self, index: int, evidence, gray: np.ndarray, pyramid, T1: np.ndarray, a1: np.ndarray):
        """Host points in the new keyframe (``gray``: the frame at the window's size, where the points are chosen;
        ``pyramid``: its images), solve the window, marginalise the oldest keyframe past KEYFRAMES; returns (T1,
        a1) after the solve and whether it succeeded. A point's start: its epipolar search in the window's
        keyframes, else the window's points near it, else the flow of the pair that ends here."""
        uv = select_points(gray, block=self.block)
        rho = self._searched_depths(pyramid, uv, T1, a1) if len(uv) else np.zeros(0)
        missing = ~np.isfinite(rho)
        if missing.any():
            rho[missing] = self._start_depths(uv[missing], T1)
        missing = ~np.isfinite(rho)
        if missing.any():
            rho[missing] = self._flow_depths(uv[missing], evidence, T1)
        keep = np.isfinite(rho) & (rho > 0)
        if not keep.any() and len(self.points.inv_depth):
            # none reached (a turn on the spot shows new ground without parallax): every point starts at the
            # window's typical depth, which holds the turn's alignment until a translation measures it
            rho = np.where(keep, rho, np.median(self.points.inv_depth))
            keep = np.isfinite(rho) & (rho > 0)
        k = len(self.keyframes)
        self.keyframes.append(_Keyframe(index, gray, pyramid))
        self.poses = np.concatenate([self.poses, T1[None]])
        self.affine = np.concatenate([self.affine, a1[None]])
        self.points = Points(np.concatenate([self.points.host, np.full(int(keep.sum()), k)]),
                             np.concatenate([self.points.uv, uv[keep]]),
                             np.concatenate([self.points.inv_depth, rho[keep]]))
        if self.gauge_step is None and self.prior is None:
            baseline = float(np.linalg.norm(T1[:3, 3] - self.poses[0, :3, 3]))
            self.gauge_step = baseline if baseline > 0 else None  # no baseline yet: the depths hold the scale
        window = DirectWindow(self.camera, tuple(f.pyramid for f in self.keyframes), self.poses, self.affine,
                              self.points)
        sol = solve_window(window, self._gauge(), self.prior, SOLVE)
        if sol.success:
            window = sol.applied_to(window)
            self.poses, self.affine, self.points = window.poses, window.affine, window.points
        if len(self.keyframes) > KEYFRAMES:
            self.final[self.keyframes[0].index] = self.poses[0].copy()
            window, self.prior = marginalize_frame(window, 0, self._gauge(), self.prior, SOLVE)
            self.keyframes.pop(0)
            self.poses, self.affine, self.points = window.poses, window.affine, window.points
            self.gauge_step = None
        return self.poses[-1].copy(), self.affine[-1].copy(), bool(sol.success)

    def _gauge(self) -> Gauge:
        return Gauge(0, None if self.gauge_step is None else (1, self.gauge_step))

    # --- resume -------------------------------------------------------------------------------------
    def state(self) -> dict:
        p = self.points
        prior = None if self.prior is None else {
            "frames": list(self.prior.frames), "H": self.prior.H.tolist(), "g": self.prior.g.tolist(),
            "poses0": self.prior.poses0.tolist(), "affine0": self.prior.affine0.tolist()}
        return {"keyframes": [{"index": f.index, "gray": _encode(f.gray)} for f in self.keyframes],
                "poses": self.poses.tolist(), "affine": self.affine.tolist(),
                "points": {"host": p.host.tolist(), "uv": p.uv.tolist(), "inv_depth": p.inv_depth.tolist()},
                "prior": prior, "gauge_step": self.gauge_step, "T": self.T.tolist(), "moving_step": self.moving_step,
                "a_last": self.a_last.tolist(), "T_out": self.T_out.tolist(),
                "pending": [{"pair": q.pair.to_state(), "keyframe": q.keyframe, "T_kf": q.T_kf.tolist(),
                             "info": q.info} for q in self.pending],
                "final": {str(k): v.tolist() for k, v in self.final.items()}}

    def restore(self, state: dict) -> None:
        self.keyframes, self._ref_key = [], None
        for f in state["keyframes"]:
            gray = _decode(f["gray"])
            self.keyframes.append(_Keyframe(f["index"], gray, build_pyramid(gray, self.camera, LEVELS)))
        self.poses = np.array(state["poses"], np.float64).reshape(-1, 4, 4)
        self.affine = np.array(state["affine"], np.float64).reshape(-1, 2)
        p = state["points"]
        self.points = Points(np.array(p["host"], np.int64), np.array(p["uv"], np.float64).reshape(-1, 2),
                             np.array(p["inv_depth"], np.float64))
        q = state["prior"]
        self.prior = None if q is None else Prior(tuple(q["frames"]), np.array(q["H"]), np.array(q["g"]),
                                                  np.array(q["poses0"]), np.array(q["affine0"]))
        self.gauge_step, self.moving_step = state["gauge_step"], state["moving_step"]
        self.T, self.a_last = np.array(state["T"], np.float64), np.array(state["a_last"], np.float64)
        self.T_out = np.array(state["T_out"], np.float64)
        self.pending = [_Pending(PairResult.from_state(q["pair"]), q["keyframe"], np.array(q["T_kf"], np.float64),
                                 q["info"]) for q in state["pending"]]
        self.final = {int(k): np.array(v, np.float64) for k, v in state["final"].items()}
