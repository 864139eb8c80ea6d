"""The direct keyframe backend of ``scale=direct``: the scale carried through a stop on a rendered drive, the points a
frame is aligned to, resume identity, and degenerate stretches (a standing camera, a blank frame) giving finite,
flagged poses."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import EXAMPLE, EXAMPLE_CALIB, example_images, interrupted_then_resumed, write_frames
from nfvo.geometry.lie import relative_poses
from nfvo.io.sequences import Sequence, open_sequence
from nfvo.pipeline.config import TrackConfig
from nfvo.pipeline.direct import triangulate
from nfvo.pipeline.stream import PoseStream

FAST = {"flow": "dis-fast", "max_pixels": 600, "scale": "direct"}
_FINISH = Sequence._finish  # a frame's reading, unperturbed


def _poses(seq, config):
    return list(PoseStream(seq, config))


def test_triangulation_inverts_a_known_pair():
    from nfvo.geometry.camera import Camera
    from nfvo.geometry.motion import discrete_from_velocity

    cam = Camera(300.0, 300.0, 159.5, 119.5, 320, 240)
    rng = np.random.default_rng(0)
    uv = rng.uniform([20, 20], [300, 220], (50, 2))
    Z = rng.uniform(2, 10, 50)
    T = discrete_from_velocity(np.array([0.2, -0.05, 0.5]), np.array([0.01, -0.02, 0.005]))[0]
    X0 = np.concatenate([cam.to_calibrated(uv), np.ones((50, 1))], 1) * Z[:, None]
    X1 = (X0 - T[:3, 3]) @ T[:3, :3]
    flow = cam.to_pixels(X1[:, :2] / X1[:, 2:]) - uv
    rho = triangulate(uv, flow, T, cam)
    ok = np.isfinite(rho)
    assert ok.mean() > 0.8  # the rest lie near the focus of expansion, without parallax to measure
    np.testing.assert_allclose(rho[ok], 1 / Z[ok], rtol=1e-9)
    assert np.isnan(triangulate(uv, flow, np.eye(4), cam)).all()  # no baseline: no depth


@pytest.fixture(scope="module")
def stop_and_go(tmp_path_factory):
    """A rendered drive that brakes from 0.8 to 0.08 m/frame, stands for ~30 frames and drives off again."""
    from nfvo.synth.layouts import synthesize

    out = tmp_path_factory.mktemp("synth") / "sag"
    synthesize(out, "tartanair", profile="driving", speed_profile="stop-and-go", frames=160, size=(320, 240),
               seed=203)
    return out


def _jittered(monkeypatch, seed: int) -> None:
    """Every frame read from now on perturbed by 0.01 grey levels of noise from ``seed`` (the benchmarks'
    ``--jitter``): the same footage to any camera, another draw of the direct window's rounding-sensitive path."""
    import dataclasses

    from nfvo.io.sequences import Frame

    def jittered(self, i, path, img, depth=True):
        frame = _FINISH(self, i, path, img, depth)
        if not isinstance(frame, Frame):
            return frame
        noise = np.random.default_rng([seed, i]).normal(0.0, 0.01, frame.gray.shape)
        return dataclasses.replace(frame, gray=(frame.gray + noise).astype(np.float32))

    monkeypatch.setattr(Sequence, "_finish", jittered)


def test_the_scale_survives_a_stop(stop_and_go, monkeypatch):
    """The frontend's motion exact (ground-truth flow), every step from the images: the steps after the stop keep
    the scale of those before it, in the median of three draws (unperturbed and two jitter seeds: one run is one
    draw of the direct window's path, which moves with the machine's rounding)."""
    ratios, standing = [], []
    for seed in (None, 1, 2):
        if seed is not None:
            _jittered(monkeypatch, seed)
        seq = open_sequence(stop_and_go)
        gt = np.linalg.norm(relative_poses(seq.ground_truth.poses)[:, :3, 3], axis=1)
        poses = _poses(seq, TrackConfig(flow="groundtruth", scale="direct"))
        assert len(poses) == len(seq) and np.isfinite([p.T_wc for p in poses]).all()
        est = np.linalg.norm(relative_poses(np.array([p.T_wc for p in poses]))[:, :3, 3], axis=1)
        stood = np.flatnonzero(gt < 0.005)
        index = np.arange(len(gt))
        # the steps of at least 0.2 m before and after the stop (braking, a step of a pixel or less is measured to
        # +-50 %, so a median of those few is a draw)
        before, after = (index < stood[0]) & (gt > 0.2), (index > stood[-1]) & (gt > 0.2)
        ratio = est / np.maximum(gt, 1e-9)
        ratios.append(np.median(ratio[after]) / np.median(ratio[before]))
        standing.append(est[stood].max() / np.median(est[gt > 0.2]))
    # measured on one machine: 0.993, 1.007, 0.991 (seeds 3-6: 0.987, 0.991, 0.996, 0.936); before a searched depth
    # that another keyframe contradicts was dropped, 0.963, 0.991, 0.778 (a restart keyframe whose points mostly took
    # wrong searched or their neighbours' depths). The default window: 0.05-0.08.
    assert np.median(ratios) == pytest.approx(1.0, abs=0.03)
    # standing, the alignment jitters by 0.019-0.053 of a moving step (before, one draw jumped 0.155 at a turn on
    # the spot)
    assert np.median(standing) < 0.05


def test_a_new_keyframes_searched_depths_match_the_depth_maps(stop_and_go, monkeypatch):
    """The depths a new keyframe's points take from the epipolar search against the rendered depth maps, at the
    window's scale (the median over the window's older points seen from the new keyframe): few wrong ones. The
    longest baseline's match alone, unchecked against the other keyframes' searches, was wrong for a fifth of them,
    and from the braking on for nearly all (too near, up to 15 times)."""
    import nfvo.pipeline.direct as direct

    seq = open_sequence(stop_and_go, stop=60)
    add, searched = direct.DirectBackend._add_keyframe, direct.DirectBackend._searched_depths
    frame, ratios, keyframe = [], [], []

    def true_inv_depth(backend, uv):
        """The depth map's inverse depth at the window's pixels uv (N, 2), through the frames' own camera."""
        depth = seq[frame[-1]].depth
        at = np.rint(seq.camera.to_pixels(backend.camera.to_calibrated(uv))).astype(int)
        at = np.clip(at, 0, [depth.shape[1] - 1, depth.shape[0] - 1])
        return 1.0 / depth[at[:, 1], at[:, 0]]

    def adding(self, index, *args):
        frame.append(index)
        return add(self, index, *args)

    def recorded(self, pyramid, uv, T1, a1):
        rho = searched(self, pyramid, uv, T1, a1)
        X = self._points_in(T1)
        X = X[X[:, 2] > 0]
        seen = self.camera.to_pixels(X[:, :2] / X[:, 2:])
        inside = (seen >= 0).all(1) & (seen[:, 0] < self.camera.width - 1) & (seen[:, 1] < self.camera.height - 1)
        scale = np.median(1.0 / X[inside, 2] / true_inv_depth(self, seen[inside]))
        ok = np.isfinite(rho)
        ratios.extend(rho[ok] / true_inv_depth(self, uv[ok]) / scale)
        keyframe.extend([frame[-1]] * int(ok.sum()))
        return rho

    monkeypatch.setattr(direct.DirectBackend, "_add_keyframe", adding)
    monkeypatch.setattr(direct.DirectBackend, "_searched_depths", recorded)
    _poses(seq, TrackConfig(flow="groundtruth", scale="direct"))
    ratios, keyframe = np.array(ratios), np.array(keyframe)
    assert len(ratios) > 500
    # one scale per keyframe: its pose's (at braking the alignment's pose puts the searched depths 0.69-0.85 of
    # the window's); the wrong matches stand out from it
    medians = {k: np.median(ratios[keyframe == k]) for k in np.unique(keyframe)}
    assert 0.6 < min(medians.values()) and max(medians.values()) < 1.5  # unchecked: up to 15
    own = ratios / np.array([medians[k] for k in keyframe])
    # 0.056 (0.027 where every searched depth needs another keyframe's agreement); unchecked: 0.21
    assert (np.abs(np.log(own)) > 0.2).mean() < 0.1


def test_direct_resume_gives_the_same_bytes(tmp_path, monkeypatch):
    from nfvo.pipeline import track as track_module

    monkeypatch.setattr(track_module, "CHECKPOINT_SECONDS", 0.0)
    seq = open_sequence(EXAMPLE, **EXAMPLE_CALIB)
    _, summary, full, resumed = interrupted_then_resumed(seq, TrackConfig(**FAST), tmp_path, 11)
    assert 0 < summary.resumed_from <= 11  # the last checkpoint before the kill (poses wait for their keyframe)
    assert resumed == full


def test_a_standing_camera_and_a_blank_frame_give_finite_flagged_poses(tmp_path):
    images = example_images()
    standing = _poses(open_sequence(write_frames(tmp_path / "still", [images[0]] * 5), **EXAMPLE_CALIB),
                      TrackConfig(**FAST))
    np.testing.assert_allclose(np.array([p.T_wc for p in standing]), np.tile(np.eye(4), (5, 1, 1)), atol=1e-6)
    frames = list(images[:8])
    frames[4] = np.full_like(frames[4], 128)
    poses = _poses(open_sequence(write_frames(tmp_path / "blank", frames), **EXAMPLE_CALIB), TrackConfig(**FAST))
    assert len(poses) == 8 and np.isfinite([p.T_wc for p in poses]).all()
    assert poses[4].window["scale_reset"]  # nothing to align the blank frame by: the frontend's motion, flagged


def test_a_turn_on_the_spot_gives_the_frontends_rotation_and_no_translation(tmp_path):
    """A camera that only turns: nothing has parallax, so no keyframe is made; every pose takes the frontend's
    rotation with no translation, flagged scale_reset. The frontend at its full pixel sample: with 600 pixels its
    rotation left 100 points past the first keyframe's 1 px parallax floor by frame 9 on one machine, and the turn
    took translations of 0.06-0.12 units there."""
    from nfvo.geometry.lie import rotation_angle
    from nfvo.synth.layouts import synthesize

    synthesize(tmp_path / "turn", "tartanair", profile="handheld", speed=0.0, rot_rate=3.0, frames=20,
               size=(320, 240), seed=11)
    seq = open_sequence(tmp_path / "turn")
    poses = _poses(seq, TrackConfig(flow="dis-fast", scale="direct"))
    T, gt = np.array([p.T_wc for p in poses]), seq.ground_truth.poses
    assert len(poses) == len(seq) and np.isfinite(T).all()
    err = rotation_angle(relative_poses(T)[:, :3, :3] @ np.swapaxes(relative_poses(gt)[:, :3, :3], 1, 2))
    assert np.degrees(err).max() < 0.5  # of 3 deg per frame (measured: 0.21)
    np.testing.assert_allclose(T[:, :3, 3], 0.0, atol=1e-12)
    assert not any(p.window.get("keyframe") for p in poses)  # the first frame carries no flags
    assert all(p.window["scale_reset"] for p in poses[1:])


def test_a_frame_is_aligned_to_every_window_point_in_view_of_the_latest_keyframe():
    """Two keyframes with known poses (T_wc) and points: the reference of the latest holds its own points as they
    are and the older keyframe's points that land inside its image, at the pixel and inverse depth an independent
    projection of their world positions gives; points behind it or outside its image are left out."""
    from types import SimpleNamespace

    from nfvo.geometry.camera import Camera
    from nfvo.geometry.motion import discrete_from_velocity
    from nfvo.pipeline.direct import DirectBackend
    from nfvo.pose.direct import Points

    cam = Camera(320.0, 320.0, 320.0, 240.0, 640, 480)
    backend = DirectBackend(TrackConfig(scale="direct"), cam, cam)
    T1 = discrete_from_velocity(np.array([0.3, 0.0, 0.5]), np.array([0.0, 0.1, 0.0]))[0]
    backend.keyframes = [SimpleNamespace(index=0), SimpleNamespace(index=4)]
    backend.poses = np.stack([np.eye(4), T1])
    rng = np.random.default_rng(3)
    uv = np.concatenate([rng.uniform([0, 0], [640, 480], (40, 2)), [[5.0, 240.0]], rng.uniform(0, 400, (5, 2))])
    Z = np.concatenate([rng.uniform(2, 8, 40), [0.3], rng.uniform(2, 8, 5)])  # the 0.3 m point ends behind T1
    host = np.r_[np.zeros(41, int), np.ones(5, int)]
    backend.points = Points(host, uv, 1 / Z)
    ref_uv, ref_rho = backend._reference(1)
    X0 = np.c_[(uv[:41] - [320, 240]) / 320, np.ones(41)] * Z[:41, None]  # host 0 is the world frame
    X1 = (X0 - T1[:3, 3]) @ T1[:3, :3]
    px = X1[:, :2] / X1[:, 2:] * 320 + [320, 240]
    seen = (X1[:, 2] > 0) & (px >= 0).all(1) & (px <= [639, 479]).all(1)
    assert 10 < seen.sum() < 40 and not seen[40]
    np.testing.assert_allclose(ref_uv, np.concatenate([px[seen], uv[41:]]), atol=1e-9)
    np.testing.assert_allclose(ref_rho, np.concatenate([1 / X1[seen, 2], 1 / Z[41:]]), rtol=1e-12)


def _desk_pair():
    """Two rendered hand-held frames over a desk, 2 frames apart (~0.2 m), at 320x240: the camera, their
    camera-to-world poses T0, T1 (metres) and their views (image, depth)."""
    from nfvo.geometry.camera import Camera
    from nfvo.synth.camera_paths import make_path
    from nfvo.synth.render import render
    from nfvo.synth.scenes import make_scene
    from nfvo.synth.textures import make_bank

    cam = Camera(240.0, 240.0, 159.5, 119.5, 320, 240)
    bank = make_bank(3, n=8, data_dir=None)
    path = make_path("handheld", 40, 4, speed=0.1, stretches=False)
    scene = make_scene("desk", path.poses[:, :3, 3], np.random.default_rng(4), len(bank), path.focus)
    T0, T1 = path.poses[10], path.poses[12]
    return cam, T0, T1, [render(scene, bank, cam, T, psf=1.0) for T in (T0, T1)]


def test_a_new_keyframes_depths_are_measured_along_epipolar_lines_not_copied():
    """Rendered hand-held frames with exact poses (T_wc), the window holding the first frame's points at their
    rendered depths: the new keyframe's points that the search accepts match the new frame's rendered depth
    (median error under 1 %; 0.26 % measured on 41 % of them), several times closer than the neighbours' median
    that would start them otherwise (1.08 %)."""
    from types import SimpleNamespace

    from nfvo.pipeline.direct import LEVELS, DirectBackend
    from nfvo.pose.direct import Points, build_pyramid, select_points

    cam, T0, T1, views = _desk_pair()
    backend = DirectBackend(TrackConfig(scale="direct"), cam, cam)
    backend.camera, backend.px = cam, 1.0  # the window at the rendered size
    uv0 = select_points(views[0].image, block=8)
    z0 = views[0].depth[uv0[:, 1].astype(int), uv0[:, 0].astype(int)]
    backend.keyframes = [SimpleNamespace(index=0, pyramid=build_pyramid(views[0].image, cam, LEVELS))]
    backend.poses, backend.affine = T0[None].copy(), np.zeros((1, 2))
    backend.points = Points(np.zeros(int(np.isfinite(z0).sum()), int), uv0[np.isfinite(z0)], 1 / z0[np.isfinite(z0)])
    uv1 = select_points(views[1].image, block=8)
    truth = 1 / views[1].depth[uv1[:, 1].astype(int), uv1[:, 0].astype(int)]
    searched = backend._searched_depths(build_pyramid(views[1].image, cam, LEVELS), uv1, T1, np.zeros(2))
    copied = backend._start_depths(uv1, T1)
    found = np.isfinite(searched) & np.isfinite(copied) & np.isfinite(truth)
    assert found.mean() > 0.3
    e_searched = np.median(np.abs(searched[found] / truth[found] - 1))
    e_copied = np.median(np.abs(copied[found] / truth[found] - 1))
    assert e_searched < 0.01 and e_copied > 3 * e_searched, (e_searched, e_copied)


@pytest.mark.parametrize("size", [(640, 480), (1241, 376)])
def test_the_windows_pixel_lengths_do_not_depend_on_the_frontends_working_size(size):
    """A larger working box changes the frontend only: the window's point spacing and keyframe parallax are pixel
    lengths of the frame at the default working box, the same fraction of the frame whatever the box (the
    window's images are those of the default box unless the frontend's are larger)."""
    from nfvo.geometry.camera import Camera, working_camera
    from nfvo.pipeline.direct import PIXEL_BOX, POINT_BLOCK, WINDOW_SIZE, DirectBackend

    default = TrackConfig()
    assert PIXEL_BOX == (default.work_width, default.work_height)  # where the pixel lengths were chosen
    cam = Camera(0.5 * size[0], 0.5 * size[0], 0.5 * size[0], 0.5 * size[1], *size)
    reference = working_camera(cam, *PIXEL_BOX)
    default_window = working_camera(cam, *WINDOW_SIZE)
    for box in (PIXEL_BOX, (640, 480), (1280, 480)):
        work = working_camera(cam, *box)
        backend = DirectBackend(TrackConfig(scale="direct", work_width=box[0], work_height=box[1]), cam, work)
        window = work if work.width > default_window.width else default_window
        assert (backend.camera.width, backend.camera.height) == (window.width, window.height)
        assert backend.px == pytest.approx(window.width / reference.width)
        assert backend.block == round(POINT_BLOCK * backend.px)
