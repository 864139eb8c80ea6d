"""Image-sequence readers: real KITTI / TartanAir / EuRoC pieces, TUM and bad-input fixtures written here."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from conftest import SHARED_DATA, shared_path
from nfvo.errors import CalibrationError, SequenceError
from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import tq_to_matrix
from nfvo.geometry.warp import flow_from_depth
from nfvo.io.sequences import TUM_CAMERAS, detect_layout, open_sequence
from nfvo.io.trajectory import read_trajectory


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _image_folder(tmp_path, n=5, size=(64, 48), names=None):
    folder = tmp_path / "imgs"
    folder.mkdir()
    names = names or [f"frame{i}.png" for i in range(n)]
    for i, name in enumerate(names):
        cv2.imwrite(str(folder / name), _texture(size[1], size[0], i))
    return folder


# ----------------------------------------------------------------------------------------------- KITTI


def test_kitti_s1_real():
    root = shared_path("kitti", "s1")
    seq = open_sequence(root)
    assert seq.layout == "kitti" and len(seq) == 51
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (718.856, 718.856, 607.1928, 185.2157)
    assert (seq.camera.width, seq.camera.height) == (1241, 376)
    np.testing.assert_allclose(seq.timestamps, np.arange(51) * 0.1)
    assert any("times.txt" in w and "10 Hz" in w for w in seq.warnings)
    gt = read_trajectory(SHARED_DATA / "kitti" / "poses" / "s1.txt", "kitti")
    assert seq.gt_frames == 51
    np.testing.assert_array_equal(seq.ground_truth.poses, gt.poses)
    np.testing.assert_allclose(seq.ground_truth.poses[0], np.eye(4), atol=1e-9)
    frame = seq[50]
    assert frame.gray.shape == (376, 1241) and frame.gray.dtype == np.float32 and frame.color is None
    assert 0 <= frame.gray.min() and frame.gray.max() <= 255 and frame.gray.std() > 10
    np.testing.assert_array_equal(frame.gray, cv2.imread(str(root / "image_0" / "000050.png"), 0))
    np.testing.assert_array_equal(frame.gt_pose, gt.poses[50])
    # the image folder itself resolves to its KITTI sequence
    assert detect_layout(root / "image_0") == ("kitti", root)


def test_kitti_dataset_layout_times_and_camera2(tmp_path):
    """dataset/sequences/XX + dataset/poses/XX.txt, a times.txt, and --camera 2 with a P2: row."""
    seq_dir = tmp_path / "dataset" / "sequences" / "07"
    (seq_dir / "image_2").mkdir(parents=True)
    (tmp_path / "dataset" / "poses").mkdir()
    for i in range(4):
        cv2.imwrite(str(seq_dir / "image_2" / f"{i:06d}.png"), _texture(40, 60, i))
    P2 = "P2: 700 0 30 44.8 0 701 20 0.2 0 0 1 0.003"
    (seq_dir / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n" + P2 + "\n")
    (seq_dir / "times.txt").write_text("\n".join(f"{0.1037 * i:.6e}" for i in range(4)) + "\n")
    rows = [np.hstack([np.eye(3), [[0.0], [0.0], [float(i)]]]).reshape(-1) for i in range(4)]
    np.savetxt(tmp_path / "dataset" / "poses" / "07.txt", rows)
    with pytest.raises(SequenceError, match="image_0.*`camera`"):
        open_sequence(seq_dir, camera=0)
    seq = open_sequence(seq_dir, camera=2)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (700, 701, 30, 20)
    np.testing.assert_allclose(seq.timestamps, 0.1037 * np.arange(4))
    assert not seq.warnings
    np.testing.assert_allclose(seq.ground_truth.positions[:, 2], np.arange(4))
    frame = seq[1]
    assert frame.color.shape == (40, 60, 3) and frame.color.dtype == np.uint8
    np.testing.assert_allclose(frame.gray, cv2.cvtColor(frame.color, cv2.COLOR_BGR2GRAY))
    # default camera: the only image_N present
    assert open_sequence(seq_dir).camera.fx == 700
    (seq_dir / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match="P2.*`intrinsics`"):
        open_sequence(seq_dir, camera=2)
    assert open_sequence(seq_dir, camera=2, fx=500).camera.cx == pytest.approx(29.5)


# ----------------------------------------------------------------------------------------------- TartanAir


def _photometric(gray0, gray1, flow, valid):
    """Mean |I0 - I1(x + flow)| on valid pixels, and the same without warping."""
    h, w = gray0.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped = cv2.remap(gray1, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR)
    return float(np.abs(gray0 - warped)[valid].mean()), float(np.abs(gray0 - gray1)[valid].mean())


@pytest.mark.parametrize("resize", [None, 320])
def test_tartanair_p000_ground_truth_agrees_with_images(resize):
    root = shared_path("tartanair", "P000")
    seq = open_sequence(root, resize=resize, stop=80)  # training frames only
    assert seq.layout == "tartanair" and len(seq) == 80 and seq.has_depth
    expect = Camera(320.0, 320.0, 320.0, 240.0, 640, 480)
    assert seq.camera == (expect if resize is None else expect.resized(320, 240))
    np.testing.assert_allclose(seq.timestamps, np.arange(80) * 0.1)
    raw_ned = np.loadtxt(root / "pose_left.txt")
    T_ned = tq_to_matrix(raw_ned[:, :3], raw_ned[:, 3:])
    frames = list(seq)
    ratios, ratios_ned = [], []
    for i in range(0, 79, 6):
        f0, f1 = frames[i], frames[i + 1]
        assert f0.depth.shape == f0.gray.shape and np.isfinite(f0.depth).all()
        flow, valid = flow_from_depth(f0.depth, np.linalg.inv(f0.gt_pose) @ f1.gt_pose, seq.camera, f1.depth)
        assert valid.mean() > 0.5
        warped, unwarped = _photometric(f0.gray, f1.gray, flow, valid)
        ratios.append(warped / unwarped)
        # the same warp with the unconverted NED poses: the conversion is what makes it work
        flow, valid = flow_from_depth(f0.depth, np.linalg.inv(T_ned[i]) @ T_ned[i + 1], seq.camera, f1.depth)
        ratios_ned.append(_photometric(f0.gray, f1.gray, flow, valid)[0] / unwarped if valid.any() else 1.0)
    # P000: about 2-3 grey levels after the warp against 6-12 without (pair 10->11 is an outlier)
    assert np.median(ratios) < 0.45 and np.mean(np.array(ratios) < 0.7) >= 0.9, ratios
    assert np.median(ratios_ned) > 0.8, ratios_ned


# ----------------------------------------------------------------------------------------------- EuRoC


# cam0 of EuRoC V1_01 (sensor.yaml), written out here as the independent reference
T_BS = np.array([[0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
                 [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
                 [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
                 [0.0, 0.0, 0.0, 1.0]])


def test_euroc_micro_real_and_T_BS():
    root = shared_path("euroc", "micro")
    seq = open_sequence(root)
    assert seq.layout == "euroc" and len(seq) == 30 and seq.undistorted
    rows = np.loadtxt(root / "mav0" / "cam0" / "data.csv", delimiter=",", dtype=np.int64, usecols=0)
    np.testing.assert_allclose(seq.timestamps, rows * 1e-9, rtol=0, atol=1e-6)
    assert seq.fps == pytest.approx(20.0, rel=1e-4)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (458.654, 457.296, 367.215, 248.375)
    gt = np.loadtxt(root / "mav0" / "state_groundtruth_estimate0" / "data.csv", delimiter=",")
    frames = list(seq)
    assert [f.index for f in frames] == list(range(30)) and seq.gt_frames == 30
    for f in frames[::7]:
        j = np.argmin(np.abs(gt[:, 0] * 1e-9 - f.timestamp))
        R_WB = Rotation.from_quat(gt[j, [5, 6, 7, 4]]).as_matrix()
        np.testing.assert_allclose(f.gt_pose[:3, 3], gt[j, 1:4] + R_WB @ T_BS[:3, 3], atol=1e-6)
        np.testing.assert_allclose(f.gt_pose[:3, :3], R_WB @ T_BS[:3, :3], atol=1e-6)
        assert f.gray.shape == (480, 752) and f.color is None
    # the camera is T_BS away from the body: about 6.8 cm
    assert np.linalg.norm(frames[0].gt_pose[:3, 3] - gt[1, 1:4]) == pytest.approx(0.0683, abs=2e-3)


def test_euroc_gt_override_is_body_poses_moved_by_T_BS():
    """--gt with the original EuRoC ground truth as TUM (body poses): nearest row within 20 ms, then T_BS."""
    root = shared_path("euroc", "micro")
    tum = root / "mav0" / "state_groundtruth_estimate0" / "groundtruth_euroc_original_tum.txt"
    seq = open_sequence(root, gt=tum)
    ref = np.loadtxt(tum)
    assert seq.gt_frames == 30 and seq.gt_path == str(tum)
    for k in (0, 29):
        j = np.argmin(np.abs(ref[:, 0] - seq.timestamps[k]))
        R = Rotation.from_quat(ref[j, 4:8]).as_matrix()
        np.testing.assert_allclose(seq.ground_truth.positions[k], ref[j, 1:4] + R @ T_BS[:3, 3], atol=1e-6)
    # the OpenVINS re-estimate (the layout's own csv) and the original agree on the camera to a few cm
    openvins = open_sequence(root).ground_truth
    assert np.abs(seq.ground_truth.positions - openvins.positions).max() < 0.05


def test_euroc_undistortion_straightens_lines(tmp_path):
    """The distorted image of a straight edge comes out straight, where the undistorted camera puts it."""
    micro = shared_path("euroc", "micro")
    cam0 = tmp_path / "seq" / "mav0" / "cam0"
    (cam0 / "data").mkdir(parents=True)
    shutil.copy(micro / "mav0" / "cam0" / "sensor.yaml", cam0 / "sensor.yaml")
    K = np.array([[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    D = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    w, h = 752, 480
    # distorted image: each pixel's undistorted normalised coords; bright left of x = 0.25 y + 0.45
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    und = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K, D).reshape(h, w, 2)
    signed = (und[..., 0] - 0.25 * und[..., 1] - 0.45) * K[0, 0]  # ~pixels
    img = np.clip(128 - 100 * signed, 0, 255).astype(np.uint8)
    names = ["1000000000.png", "1050000000.png"]
    for name in names:
        cv2.imwrite(str(cam0 / "data" / name), img)
    (cam0 / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{n[:-4]},{n}\n" for n in names))

    def edge_residual(gray):
        """Sub-pixel column of the bright-to-dark crossing of 128 in each row, and its deviation from a line."""
        rows = np.arange(40, h - 40)
        g = gray[rows].astype(np.float64)
        k = np.argmax(g < 128, axis=1)
        a, b = g[np.arange(len(rows)), k - 1], g[np.arange(len(rows)), k]
        us = k - 1 + (a - 128) / (a - b)
        return rows, us, np.abs(np.polyval(np.polyfit(rows, us, 1), rows) - us).max()

    seq = open_sequence(tmp_path / "seq")
    assert seq.gt_frames == 0 and seq.ground_truth is None
    _, _, before = edge_residual(img.astype(np.float32))
    rows, us, after = edge_residual(seq[0].gray)
    assert before > 3.0 and after < 0.3, (before, after)
    c = seq.camera
    expect = c.fx * (0.25 * (rows - c.cy) / c.fy + 0.45) + c.cx
    assert np.abs(us - expect).max() < 0.3


# ----------------------------------------------------------------------------------------------- TUM


def _tum_fixture(tmp_path, name="rgbd_dataset_freiburg3_fixture", n=8, gt_rows=slice(None), offset=0.004):
    """A TUM RGB-D layout: rgb/depth PNGs, rgb.txt, depth.txt, and rows of the real fr1/xyz ground truth."""
    gt_src = SHARED_DATA / "trajectories" / "freiburg1_xyz-groundtruth.txt"
    if not gt_src.exists():
        pytest.skip("real TUM ground truth not present")
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    lines = [ln for ln in gt_src.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    gt_lines = lines[gt_rows]
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")
    t0 = float(lines[0].split()[0])
    stamps = t0 + 0.5 + np.arange(n) / 30.0
    rgb, dep = ["# color images"], ["# depth maps"]
    for i, t in enumerate(stamps):
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), _texture(480, 640, i))
        depth = np.full((480, 640), 5000 + 100 * i, np.uint16)
        depth[:10] = 0
        cv2.imwrite(str(root / "depth" / f"{t + offset:.6f}.png"), depth)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + offset:.6f} depth/{t + offset:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    gt = np.array([[float(v) for v in ln.split()] for ln in gt_lines])
    return root, stamps, gt


def test_tum_fixture_fr3(tmp_path):
    root, stamps, gt = _tum_fixture(tmp_path)
    seq = open_sequence(root)
    assert seq.layout == "tum" and len(seq) == 8 and not seq.undistorted
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == TUM_CAMERAS["freiburg3"][0]
    np.testing.assert_allclose(seq.timestamps, stamps, atol=1e-6)
    frames = list(seq)
    for i, f in enumerate(frames):
        assert np.isnan(f.depth[:10]).all()
        np.testing.assert_allclose(f.depth[10:], (5000 + 100 * i) / 5000.0)
        j = np.argmin(np.abs(gt[:, 0] - f.timestamp))
        assert abs(gt[j, 0] - f.timestamp) < 0.02
        np.testing.assert_allclose(f.gt_pose[:3, 3], gt[j, 1:4])
        np.testing.assert_allclose(f.gt_pose[:3, :3], Rotation.from_quat(gt[j, 4:8]).as_matrix(), atol=1e-9)
        np.testing.assert_array_equal(f.color, _texture(480, 640, i))
    pos = np.array([f.gt_pose[:3, 3] for f in frames])
    assert seq.ground_truth.length_m == pytest.approx(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())


def test_tum_fr1_undistorts_and_unknown_camera_needs_flags(tmp_path):
    root, _, _ = _tum_fixture(tmp_path, name="rgbd_dataset_freiburg1_xyz", n=2)
    seq = open_sequence(root)
    assert seq.undistorted and (seq.camera.fx, seq.camera.cy) == (517.3, 255.3)
    f = seq[0]
    assert not np.array_equal(f.color, _texture(480, 640, 0))  # remapped
    other, _, _ = _tum_fixture(tmp_path / "b", name="my_recording", n=2)
    with pytest.raises(CalibrationError, match="freiburg.*`intrinsics`"):
        open_sequence(other)
    seq = open_sequence(other, fx=525, fy=525, cx=319.5, cy=239.5)
    assert seq.camera == Camera(525, 525, 319.5, 239.5, 640, 480) and not seq.undistorted


def test_renamed_tum_folder_takes_the_camera_from_the_rgb_txt_header(tmp_path):
    """A few real fr1/rpy frames in a folder of another name: freiburg1 from '# file: ...freiburg1_rpy.bag'."""
    real = shared_path("tum", "rgbd_dataset_freiburg1_rpy")
    copy = tmp_path / "office_take_2"
    (copy / "rgb").mkdir(parents=True)
    lines = (real / "rgb.txt").read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    rows = [ln for ln in lines if ln and not ln.startswith("#")][:3]
    assert "# file: 'rgbd_dataset_freiburg1_rpy.bag'" in header
    for row in rows:
        shutil.copy(real / row.split()[1], copy / row.split()[1])
    (copy / "rgb.txt").write_text("\n".join(header + rows) + "\n")
    seq, ref = open_sequence(copy), open_sequence(real, stop=3)
    K, D = TUM_CAMERAS["freiburg1"]
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == K == (517.3, 516.5, 318.6, 255.3)
    assert seq.undistorted and "freiburg1" in seq.calib_from and "rgb.txt" in seq.calib_from
    assert D == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    for a, b in zip(seq, ref, strict=True):
        np.testing.assert_array_equal(a.gray, b.gray)
    raw = cv2.imread(str(real / rows[0].split()[1]), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    assert np.abs(seq[0].gray - raw).mean() > 1.0  # remapped, not the raw image


def test_tum_ground_truth_not_covering_frames_warns(tmp_path):
    # ground truth ends 0.6 s after its first stamp; frames run 0.5 .. 0.5 + 19/30 s
    root, stamps, gt = _tum_fixture(tmp_path, n=20, gt_rows=slice(0, 60))
    seen = []
    seq = open_sequence(root, warn=seen.append)
    covered = int(np.sum(stamps <= gt[-1, 0] + 0.02))
    assert 0 < covered < 20 and seq.gt_frames == covered
    assert any(f"covers {covered} of 20 frames" in w for w in seen)


# ----------------------------------------------------------------------------------------------- folder / video


def test_folder_natural_sort_fov_times(tmp_path):
    folder = _image_folder(tmp_path, names=["img10.png", "img2.png", "img1.png"])
    with pytest.raises(CalibrationError, match="`intrinsics`.*`fov`"):
        open_sequence(folder)
    seq = open_sequence(folder, fov=90.0)
    assert seq.camera == Camera.from_fov(90.0, 64, 48)
    assert [f.path.rsplit("/", 1)[1] for f in seq] == ["img1.png", "img2.png", "img10.png"]
    assert any("10 Hz" in w for w in seq.warnings)
    np.testing.assert_allclose(open_sequence(folder, fx=50, fps=4).timestamps, [0, 0.25, 0.5])
    (folder / "times.txt").write_text("3.0\n3.5\n4.25\n")
    seq = open_sequence(folder, fx=50)
    np.testing.assert_allclose(seq.timestamps, [3.0, 3.5, 4.25])
    assert seq.camera == Camera(50, 50, 31.5, 23.5, 64, 48) and not seq.warnings


def test_video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (64, 48))
    for i in range(12):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()
    seq = open_sequence(path, fov=60, start=2, stride=3)
    assert seq.layout == "video" and len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, [2 / 25, 5 / 25, 8 / 25, 11 / 25])
    means = [f.gray.mean() for f in seq]
    np.testing.assert_allclose(means, [40, 100, 160, 220], atol=3)
    assert open_sequence(path, fov=60, fps=5).timestamps[1] == pytest.approx(0.2)


# ----------------------------------------------------------------------------------------------- selection, resize


@settings(max_examples=25, deadline=None)
@given(start=st.integers(0, 12), stop=st.one_of(st.none(), st.integers(0, 14)), stride=st.integers(1, 5))
def test_selection_matches_range(tmp_path_factory, start, stop, stride):
    folder = _SELECTION_FOLDER.get("path")
    if folder is None:
        folder = _image_folder(tmp_path_factory.mktemp("sel"), n=10, size=(16, 12))
        (folder / "times.txt").write_text("".join(f"{1.5 * i + 7}\n" for i in range(10)))
        _SELECTION_FOLDER["path"] = folder
    expect = np.arange(10)[start:stop:stride]
    if len(expect) == 0:
        with pytest.raises(SequenceError, match="selects no frames"):
            open_sequence(folder, fx=10, start=start, stop=stop, stride=stride)
        return
    seq = open_sequence(folder, fx=10, start=start, stop=stop, stride=stride)
    np.testing.assert_array_equal(seq.frame_indices, expect)
    np.testing.assert_allclose(seq.timestamps, 1.5 * expect + 7)


_SELECTION_FOLDER: dict = {}


@pytest.mark.parametrize("kwargs, size", [({"resize": 32}, (32, 24)), ({"max_width": 40}, (40, 30)),
                                          ({"max_width": 100}, (64, 48)), ({"resize": 100}, (100, 75))])
def test_resize_scales_camera(tmp_path, kwargs, size):
    folder = _image_folder(tmp_path, n=2)
    seq = open_sequence(folder, fx=50, fy=51, cx=30, cy=20, **kwargs)
    base = Camera(50, 51, 30, 20, 64, 48)
    assert seq.camera == (base if size == (64, 48) else base.resized(*size))
    f = seq[0]
    assert f.gray.shape == (size[1], size[0]) and f.color.shape == (size[1], size[0], 3)


def test_threaded_frames_equal_serial_and_stop_early(tmp_path):
    seq = open_sequence(_image_folder(tmp_path, n=12), fx=40)
    serial = list(seq.frames(workers=1))
    threaded = list(seq.frames(workers=2, prefetch=3))
    assert [f.index for f in threaded] == list(range(12))
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a.gray, b.gray)
    it = iter(seq)
    next(it)
    it.close()  # stopping early must not hang or leak the pool


# ----------------------------------------------------------------------------------------------- bad input


def test_missing_and_empty(tmp_path):
    with pytest.raises(SequenceError, match="no such file or folder"):
        open_sequence(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SequenceError, match="empty: no images"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(SequenceError, match="no such ground-truth file"):
        open_sequence(_image_folder(tmp_path, n=2), fx=10, gt=tmp_path / "gt.txt")


def test_corrupt_image_in_the_middle(tmp_path):
    folder = _image_folder(tmp_path, n=6)
    (folder / "frame3.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    seq = open_sequence(folder, fx=40)
    with pytest.raises(SequenceError, match=r"frame3\.png: cannot decode.*`skip_bad`"):
        list(seq)
    seen = []
    seq = open_sequence(folder, fx=40, skip_bad=True, warn=seen.append)
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1, 2, 4, 5]
    np.testing.assert_allclose([f.timestamp for f in frames], [0, 0.1, 0.2, 0.4, 0.5])
    assert any("frame3.png" in w for w in seen)


def test_mixed_sizes(tmp_path):
    folder = _image_folder(tmp_path, n=4)
    cv2.imwrite(str(folder / "frame2.png"), _texture(50, 64))
    seq = open_sequence(folder, fx=40)
    with pytest.raises(SequenceError, match=r"frame2\.png: image is 64x50 but the sequence is 64x48"):
        seq.check_sizes()
    with pytest.raises(SequenceError, match=r"frame2\.png"):
        list(seq)
    seq = open_sequence(folder, fx=40, skip_bad=True)
    assert [f.index for f in seq] == [0, 1, 3]


def test_bad_options(tmp_path):
    folder = _image_folder(tmp_path, n=2)
    with pytest.raises(SequenceError, match="`resize` or `max_width`"):
        open_sequence(folder, fx=10, resize=10, max_width=10)
    with pytest.raises(SequenceError, match="`camera`"):
        open_sequence(folder, fx=10, camera=1)
    with pytest.raises(SequenceError, match="`fov`"):
        open_sequence(folder, fov=200)
    with pytest.raises(SequenceError, match="rgb.txt"):
        open_sequence(folder, layout="tum")


def test_downsized_tartanair_copy_scales_the_default_intrinsics():
    """The bundled sample (P000 at 320x240) keeps TartanAir's field of view: fx = 160, cx = 159.75."""
    root = Path(__file__).resolve().parents[1] / "examples" / "tartanair_p000_val"
    seq = open_sequence(root)
    assert seq.layout == "tartanair" and len(seq) == 20
    assert seq.camera == Camera(320.0, 320.0, 320.0, 240.0, 640, 480).resized(320, 240)


def test_generated_sequences_read_back_without_flags(tmp_path):
    """A TUM folder of any name and a KITTI dataset root written by nfvo synth open as they are."""
    from nfvo.synth.layouts import synthesize

    tum = synthesize(tmp_path / "desk", "tum", frames=3, size=(160, 120), seed=2)
    seq = open_sequence(tum.path)
    assert seq.layout == "tum" and seq.calib_from == "nfvo_synth.json"
    assert (seq.camera.fx, seq.camera.cy) == (tum.camera.fx, tum.camera.cy)
    kitti = synthesize(tmp_path / "kitti", "kitti", frames=3, size=(160, 48), seed=2)
    seq = open_sequence(kitti.path)
    assert seq.layout == "kitti" and seq.path == kitti.path / "sequences" / "00" and seq.gt_frames == 3
