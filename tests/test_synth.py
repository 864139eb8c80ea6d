"""Synthetic generator: exact depth and flow against closed forms, the motion-field formula, layouts, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import SHARED_DATA
from nfvo.geometry import Camera, camera_to_ned, discrete_from_velocity, ned_to_camera, so3_exp
from nfvo.geometry.warp import image_gradient
from nfvo.synth.camera_paths import DEFAULTS, PROFILES, make_path
from nfvo.synth.dataset import SynthPairs
from nfvo.synth.layouts import METADATA, synthesize
from nfvo.synth.render import Nuisance, instantaneous_flow, pair_flow, render, render_pair
from nfvo.synth.scenes import SCENE_KINDS, Scene, make_scene
from nfvo.synth.textures import TARTANAIR_TRAIN_FRAMES, make_bank, real_image_paths

CAM = Camera(100.0, 100.0, 63.5, 47.5, 128, 96)


@pytest.fixture(scope="module")
def bank():
    return make_bank(3, n=8, data_dir=None)


def _wall_scene(distance=4.0, normal_tilt=0.0, box=False) -> Scene:
    """A big textured wall facing the camera (optionally tilted about y), and optionally a box in front."""
    c, s = np.cos(normal_tilt), np.sin(normal_tilt)
    e1 = np.array([c, 0.0, -s])
    e2 = np.array([0.0, 1.0, 0.0])
    centre = np.array([0.0, 0.0, distance])
    faces = [(centre - 20 * e1 - 20 * e2, e1, e2, (40.0, 40.0), False)]
    if box:  # the front face of a box at 2 m: one-sided, normal towards the camera
        faces.append((np.array([-0.5, -0.5, 2.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]),
                      (1.0, 1.0), True))
    n = len(faces)
    return Scene("test", np.stack([f[0] for f in faces]), np.stack([f[1] for f in faces]),
                 np.stack([f[2] for f in faces]), np.array([f[3] for f in faces]), np.array([f[4] for f in faces]),
                 np.arange(n) % 8, np.full(n, 0.01), np.zeros((n, 2)), np.ones(n))


def _scene_for(kind: str, bank, seed=1, frames=40, speed=None):
    profile = {"canyon": "driving", "desk": "handheld"}.get(kind, "drone")
    path = make_path(profile, frames, seed, speed=speed)
    return make_scene(kind, path.poses[:, :3, 3], np.random.default_rng(seed), len(bank), path.focus), path


def _warp(image1, flow):
    import cv2

    v, u = np.mgrid[0 : flow.shape[0], 0 : flow.shape[1]].astype(np.float32)
    return cv2.remap(image1, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR)


# ------------------------------------------------------------------------------------------ exact depth


def test_depth_of_a_slanted_plane_is_the_closed_form(bank):
    tilt = 0.5
    view = render(_wall_scene(4.0, tilt), bank, CAM, np.eye(4))
    xy = CAM.calibrated_grid()
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])  # e1 x e2 of the wall
    expected = (n @ np.array([0.0, 0.0, 4.0])) / (xy[..., 0] * n[0] + n[2])
    np.testing.assert_allclose(view.depth, expected, rtol=1e-6)
    assert (view.face == 0).all()


def test_occluding_box_hides_the_wall_and_invalidates_its_flow(bank):
    scene = _wall_scene(4.0, box=True)
    v0 = render(scene, bank, CAM, np.eye(4))
    assert v0.depth[48, 64] == pytest.approx(2.0, rel=1e-6) and v0.face[48, 64] == 1
    assert v0.depth[5, 5] == pytest.approx(4.0, rel=1e-6)
    T1 = np.eye(4)
    T1[0, 3] = 0.3  # move right: the box slides left over the wall
    v1 = render(scene, bank, CAM, T1)
    flow, valid = pair_flow(v0, v1, T1, CAM)
    # wall pixels just left of the box are covered in frame i+1; box pixels stay visible
    assert valid[48, 64]
    u_box_left = int(np.ceil(63.5 - 0.25 * 100))
    assert not valid[48, u_box_left - 3]
    np.testing.assert_allclose(flow[48, 64], [-0.3 * 100 / 2.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(flow[5, 100], [-0.3 * 100 / 4.0, 0.0], atol=1e-3)
    assert not valid[5, 5]  # lands outside frame i+1


@given(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05))
@settings(max_examples=10, deadline=None)
def test_pure_rotation_flow_is_the_homography(bank, wx, wy, wz):
    """Under pure rotation the flow is x' ~ K R^T K^-1 x, whatever the depth (an invariance)."""
    scene, path = _scene_for("room", bank)
    T0 = path.poses[5]
    T_rel = discrete_from_velocity(np.zeros(3), np.array([wx, wy, wz]))[0]
    v0, v1 = render(scene, bank, CAM, T0), render(scene, bank, CAM, T0 @ T_rel)
    flow, valid = pair_flow(v0, v1, T_rel, CAM)
    grid = CAM.pixel_grid()
    h = np.concatenate([grid, np.ones(grid.shape[:2] + (1,))], -1) @ (CAM.K @ T_rel[:3, :3].T @ np.linalg.inv(CAM.K)).T
    expected = h[..., :2] / h[..., 2:] - grid
    assert valid.mean() > 0.5
    np.testing.assert_allclose(flow[valid], expected[valid], atol=2e-3)


# ------------------------------------------------------------------------------------------ ground truth flow


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_flow_warps_frame_i_plus_1_onto_frame_i(bank, kind):
    """Frame i+1 warped by the ground truth reproduces frame i (bilinear sampling limits it to ~1 grey level)."""
    scene, path = _scene_for(kind, bank, speed=0.03 if kind == "desk" else None)  # a few pixels of motion
    for k in (3, 20):
        pair = render_pair(scene, bank, CAM, path.poses[k], path.poses[k + 1])
        v = pair.valid
        before = np.median(np.abs(pair.image1 - pair.image0)[v])
        after = np.median(np.abs(_warp(pair.image1, pair.flow) - pair.image0)[v])
        assert v.mean() > 0.5
        assert after < 0.35 * before and after < 2.0, (kind, k, before, after)
        # and no nearby flow does better: the error is at its minimum at the ground truth
        for shift in ([0.3, 0.0], [0.0, -0.3], [-0.2, 0.2]):
            worse = np.median(np.abs(_warp(pair.image1, pair.flow + np.float32(shift)) - pair.image0)[v])
            assert worse > after, (kind, k, shift, worse, after)


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_flow_lands_on_the_same_surface_point_exactly(bank, kind):
    """Interpolation-free check: inside a planar face 1/Z is affine in pixels, so frame i+1's inverse depth
    sampled bilinearly at x + u(x) must equal 1/z of the moved point to float precision."""
    import cv2

    scene, path = _scene_for(kind, bank)
    T0, T1 = path.poses[12], path.poses[13]
    v0, v1 = render(scene, bank, CAM, T0), render(scene, bank, CAM, T1)
    T_rel = np.linalg.inv(T0) @ T1
    flow, valid = pair_flow(v0, v1, T_rel, CAM)
    xy = CAM.calibrated_grid()
    X = np.stack([xy[..., 0], xy[..., 1], np.ones_like(xy[..., 0])], -1) * v0.depth[..., None].astype(np.float64)
    z1 = ((X - T_rel[:3, 3]) @ T_rel[:3, :3])[..., 2]
    grid = CAM.pixel_grid()
    u1, v1_ = grid[..., 0] + flow[..., 0], grid[..., 1] + flow[..., 1]
    inv1 = (1.0 / v1.depth).astype(np.float32)
    sampled = cv2.remap(inv1, u1.astype(np.float32), v1_.astype(np.float32), cv2.INTER_LINEAR)
    # only where all four bilinear neighbours in frame i+1 show the pixel's own face
    u0, w0 = np.clip(np.floor(u1).astype(int), 0, 126), np.clip(np.floor(v1_).astype(int), 0, 94)
    same = valid & (u1 >= 0) & (u1 <= 127) & (v1_ >= 0) & (v1_ <= 95)
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
        same &= v1.face[w0 + dv, u0 + du] == v0.face
    assert same.mean() > 0.3
    np.testing.assert_allclose(sampled[same], 1.0 / z1[same], rtol=2e-4)


def _normal_flow_by_hand(grad, depth, V, Om, cam):
    """n = (1/Z)(g.A)V + (g.B)Omega written out component by component (calibrated units)."""
    g = grad / np.maximum(np.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)
    xy = cam.calibrated_grid()
    x, y = xy[..., 0], xy[..., 1]
    gx, gy = g[..., 0], g[..., 1]
    gA = np.stack([-gx, -gy, gx * x + gy * y], -1)
    gB = np.stack([gx * x * y + gy * (y * y + 1), -gx * (x * x + 1) - gy * x * y, gx * y - gy * x], -1)
    return (gA @ V) / depth + gB @ Om


def test_instantaneous_normal_flow_equals_the_motion_field_formula(bank):
    """Generator path model='instantaneous' against the paper's formula, to float precision."""
    scene, path = _scene_for("clutter", bank)
    pair = render_pair(scene, bank, CAM, path.poses[10], path.poses[11], model="instantaneous")
    expected = _normal_flow_by_hand(pair.grad.astype(np.float64), pair.depth0.astype(np.float64), pair.V,
                                    pair.Omega, CAM)
    m = pair.grad_mask
    g = np.where(m[..., None], pair.grad, 1.0)
    g = g / np.linalg.norm(g, axis=-1, keepdims=True)
    got = (pair.normal_flow * g).sum(-1) / CAM.fx  # signed magnitude, calibrated units (fx = fy)
    assert m.sum() > 500
    scale = np.abs(expected[m]).max()
    np.testing.assert_allclose(got[m], expected[m], rtol=0, atol=2e-6 * scale)


def test_discrete_flow_converges_to_the_instantaneous_field(bank):
    """Render two frames an eps-small motion apart: flow/eps -> (1/Z)AV + BOmega with error O(eps)."""
    scene, path = _scene_for("room", bank)
    T0 = path.poses[8]
    V, Om = np.array([0.2, -0.1, 0.5]), np.array([0.02, -0.03, 0.01])
    v0 = render(scene, bank, CAM, T0)
    u_inst = instantaneous_flow(v0.depth, V, Om, CAM).astype(np.float64)
    errors = []
    for eps in (1e-2, 1e-3):
        T_rel = discrete_from_velocity(eps * V, eps * Om)[0]
        v1 = render(scene, bank, CAM, T0 @ T_rel)
        flow, valid = pair_flow(v0, v1, T_rel, CAM)
        errors.append(np.abs(flow[valid] / eps - u_inst[valid]).max() / np.abs(u_inst[valid]).max())
    assert errors[1] < 2e-3
    assert errors[1] < errors[0] / 5  # first order: 10x smaller motion, ~10x smaller relative error


# ------------------------------------------------------------------------------------------ paths, nuisances


@pytest.mark.parametrize("profile", PROFILES)
def test_path_speed_and_stretches(profile):
    speed = DEFAULTS[profile].speed * 1.5
    path = make_path(profile, 150, 4, speed=speed, rot_rate=1.0)
    steps = np.linalg.norm(np.diff(path.poses[:, :3, 3], axis=0), axis=1)
    kinds = {k for _, _, k in path.segments}
    assert {"rotation", "static"} & kinds
    for a, b, kind in path.segments:
        inner = steps[a + 3 : b - 3]
        if len(inner) == 0:
            continue
        if kind == "moving":
            # arc length per frame is exact; the chord is shorter where the curve turns sharply
            assert np.median(inner) == pytest.approx(speed, rel=0.02) and inner.max() <= speed * 1.0001
            assert inner.min() > 0.8 * speed
        elif kind == "rotation":
            assert inner.max() < 1e-9
        else:
            assert inner.max() < 0.02 * speed * 1.05
    R = path.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_exposure_nuisance_scales_the_second_frame(bank):
    scene, path = _scene_for("room", bank)
    clean = render_pair(scene, bank, CAM, path.poses[3], path.poses[4])
    dark = render_pair(scene, bank, CAM, path.poses[3], path.poses[4], nuisance=Nuisance(gain=0.8))
    np.testing.assert_array_equal(dark.image0, clean.image0)
    np.testing.assert_allclose(dark.image1, np.clip(clean.image1 * 0.8, 0, 255), rtol=1e-6)
    np.testing.assert_array_equal(dark.flow, clean.flow)


# ------------------------------------------------------------------------------------------ dataset


def test_dataset_is_deterministic_per_index_and_complete():
    a = SynthPairs(40, (96, 72), seed=5, data_dir=None, pairs_per_scene=4)
    b = SynthPairs(40, (96, 72), seed=5, data_dir=None, pairs_per_scene=4)
    for i in (13, 2, 13):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    item = a[7]
    assert item["image0"].shape == (72, 96) and item["flow"].shape == (72, 96, 2)
    assert item["flow"].dtype == np.float32 and item["valid"].dtype == bool and item["K"].shape == (3, 3)
    np.testing.assert_array_equal(item["normal_flow"][~item["valid"]], 0)
    np.testing.assert_allclose(item["grad"], image_gradient(item["image0"]))
    c = SynthPairs(40, (96, 72), seed=6, data_dir=None)
    assert not np.array_equal(c[7]["image0"], item["image0"])
    with pytest.raises(IndexError):
        a[40]


def test_real_textures_use_the_training_split_only():
    assert real_image_paths(None) == [] and not make_bank(0, n=4, data_dir=None).real_images
    if not SHARED_DATA.exists():
        pytest.skip("real data not present")
    paths = real_image_paths(SHARED_DATA)
    tartan = [p for p in paths if "tartanair" in str(p)]
    assert len(tartan) == TARTANAIR_TRAIN_FRAMES
    assert max(int(p.name[:6]) for p in tartan) == TARTANAIR_TRAIN_FRAMES - 1
    real = make_bank(0, n=12, data_dir=SHARED_DATA)
    assert real.real_images and real.sources and "real" in real.kinds
    assert all(not s.startswith("tartanair") or int(Path(s).name[:6]) < 80 for s in real.sources)


# ------------------------------------------------------------------------------------------ layouts


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("layout", ["tartanair", "tum", "kitti"])
def test_same_seed_same_bytes_and_the_reader_reads_it_back(tmp_path, layout):
    from nfvo.io.sequences import open_sequence

    kw = dict(profile="drone", frames=4, size=(96, 72), seed=11)
    a = synthesize(tmp_path / "a_freiburg3", layout, **kw)
    b = synthesize(tmp_path / "b_freiburg3", layout, **kw)
    assert _digest(a.path) == _digest(b.path)
    assert _digest(synthesize(tmp_path / "c", layout, **dict(kw, seed=12)).path) != _digest(a.path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_freiburg3", "b_freiburg3", "c"]  # no temp left
    seq_path = a.path / "sequences" / "00" if layout == "kitti" else a.path
    cam = a.camera
    seq = open_sequence(seq_path, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy)
    assert seq.layout == layout and len(seq) == 4
    truth = make_path("drone", 4, 11).poses
    if layout == "kitti":
        truth = np.linalg.inv(truth[0]) @ truth
    np.testing.assert_allclose(seq.ground_truth.poses, truth, atol=1e-9)
    assert (a.path / METADATA).is_file()


def test_tum_depth_png_round_trip(tmp_path):
    import cv2

    res = synthesize(tmp_path / "t", "tum", profile="handheld", frames=2, size=(96, 72), seed=3)
    path = make_path("handheld", 2, 3)
    name = sorted((res.path / "depth").iterdir())[0]
    d = cv2.imread(str(name), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16
    header = (res.path / "groundtruth.txt").read_text().splitlines()[:3]
    assert all(h.startswith("#") for h in header)
    bank = make_bank(3, data_dir=None)
    scene = make_scene("desk", path.poses[:, :3, 3], np.random.default_rng([3, 0x5CE]), len(bank), path.focus)
    depth = render(scene, bank, res.camera, path.poses[0]).depth
    ok = d > 0
    np.testing.assert_allclose(d[ok] / 5000.0, depth[ok], atol=1.01e-4)


def test_tartanair_poses_round_trip_through_ned(tmp_path):
    from nfvo.io.trajectory import read_trajectory

    res = synthesize(tmp_path / "ta", "tartanair", profile="drone", frames=5, size=(64, 48), seed=2)
    raw = np.loadtxt(res.path / "pose_left.txt")
    truth = make_path("drone", 5, 2).poses
    from nfvo.geometry import tq_to_matrix

    np.testing.assert_allclose(ned_to_camera(tq_to_matrix(raw[:, :3], raw[:, 3:])), truth, atol=1e-9)
    np.testing.assert_allclose(camera_to_ned(ned_to_camera(truth)), truth, atol=1e-12)
    np.testing.assert_allclose(read_trajectory(res.path / "pose_left.txt", "tartanair").poses, truth, atol=1e-9)
    # NED forward (x) is camera z: a camera moving along its z moves along NED x
    fwd = np.eye(4)
    fwd[2, 3] = 1.0
    assert camera_to_ned(fwd)[0, 3] == pytest.approx(1.0)
    R = so3_exp(np.array([[0.0, 0.3, 0.0]]))[0]  # yaw about camera y (down) is about NED z (down)
    T = np.eye(4)
    T[:3, :3] = R
    np.testing.assert_allclose(camera_to_ned(T)[:3, :3], so3_exp(np.array([[0.0, 0.0, 0.3]]))[0], atol=1e-12)


def test_interrupted_run_leaves_nothing(tmp_path):
    def stop(done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        synthesize(tmp_path / "x", "tartanair", frames=5, size=(48, 32), progress=stop)
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_a_non_empty_out_and_forces(tmp_path):
    from nfvo.cli import cli

    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    args = ["synth", str(out), "--frames", "3", "--size", "48x32", "--json"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2 and "not empty" in r.output and (out / "keep.txt").exists()
    r = CliRunner().invoke(cli, args + ["--force"])
    assert r.exit_code == 0, r.output
    assert not (out / "keep.txt").exists() and len(list((out / "image_left").iterdir())) == 3
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "y"), "--size", "big"])
    assert r.exit_code == 2 and "--size" in r.output


def _image_dir(path: Path, n: int = 3) -> Path:
    import cv2

    path.mkdir(parents=True)
    rng = np.random.default_rng(5)
    for i in range(n):
        cv2.imwrite(str(path / f"img{i}.png"), rng.integers(0, 256, (96, 128), dtype=np.uint8))
    return path


def test_nothing_reads_real_images_unless_asked(tmp_path):
    """Without --textures (or data_dir) synth and the training set use procedural textures only: no folder is
    looked up beside the checkout, so the output is the same on every machine."""
    import nfvo.synth.textures as textures
    from nfvo.cli import cli
    from nfvo.synth.dataset import SynthPairs

    assert SynthPairs(4, (48, 32), seed=1).data_dir is None
    assert not hasattr(textures, "default_data_dir")
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "out"), "--frames", "3", "--size", "48x32", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["textures"]["real_images"] is False


def test_textures_folder_is_used_when_given(tmp_path):
    from nfvo.cli import cli

    images = _image_dir(tmp_path / "imgs")
    args = ["synth", "--frames", "3", "--size", "48x32", "--json"]
    r = CliRunner().invoke(cli, [args[0], str(tmp_path / "real"), *args[1:], "--textures", str(images)])
    assert r.exit_code == 0, r.output
    meta = json.loads(r.stdout)["textures"]
    assert meta["real_images"] and set(meta["real_sources"]) <= {"img0.png", "img1.png", "img2.png"}
    assert CliRunner().invoke(cli, [args[0], str(tmp_path / "proc"), *args[1:]]).exit_code == 0
    assert _digest(tmp_path / "real") != _digest(tmp_path / "proc")
    for bad, needle in ((tmp_path / "none", "no such folder"), (tmp_path / "proc" / "depth_left", "no PNG or JPEG")):
        r = CliRunner().invoke(cli, [args[0], str(tmp_path / "x"), *args[1:], "--textures", str(bad)])
        assert r.exit_code == 2 and needle in r.stderr and "\n" not in r.stderr.strip(), r.stderr


def test_default_profiles_give_sub_pixel_to_tens_of_pixels():
    """Image motion of the training set spans sub-pixel to tens of pixels at 320x240."""
    ds = SynthPairs(64, (320, 240), seed=0, data_dir=None, pairs_per_scene=4, nuisance=0)
    means = [np.linalg.norm(it["flow"], axis=-1)[it["valid"]].mean() for it in (ds[i] for i in range(0, 64, 4))]
    assert min(means) < 1.0 and max(means) > 10.0
    assert DEFAULTS["driving"].scene == "canyon"
