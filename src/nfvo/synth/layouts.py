"""Write synthetic sequences in the real datasets' on-disk layouts, so every sequence reader is exercised.

- ``tartanair``: ``image_left/NNNNNN_left.png`` (RGB, grey replicated), ``depth_left/NNNNNN_left_depth.npy``
  (float32 metres), ``pose_left.txt`` (NED ``tx ty tz qx qy qz qw``); camera fx = fy = 320, cx = 320, cy = 240
  at 640x480 (TartanAir's), scaled for other sizes.
- ``tum``: ``rgb/<t>.png``, ``depth/<t>.png`` (16-bit, 5000 per metre, 0 = no reading beyond 13.1 m),
  ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` with TUM's ``#`` header lines; camera: TUM freiburg3's
  published (undistorted) intrinsics at 640x480, scaled.
- ``kitti``: ``sequences/XX/image_0/NNNNNN.png`` (grey), ``calib.txt`` (``P0:`` .. ``P3:``, ``Tr:``),
  ``times.txt``, ``poses/XX.txt`` (first pose identity, as in KITTI); camera KITTI 00-02's at 1241x376, scaled.

Every layout also gets ``nfvo_synth.json``: seed, profile, scene, camera, the real-image textures used (none
unless a ``textures`` folder is given); the TartanAir and TUM readers take the camera from it. Output is written into a temporary folder beside ``out`` and renamed at the end, so an interrupted run
leaves nothing half-written; the same arguments give byte-identical files.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nfvo.choices import SPEED_PROFILES
from nfvo.choices import SYNTH_LAYOUTS as LAYOUTS
from nfvo.errors import InputError
from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import inverse
from nfvo.io.files import atomic_folder, refuse_non_empty
from nfvo.io.layouts.base import SYNTH_METADATA
from nfvo.io.layouts.tartanair import TARTANAIR_INTRINSICS, TARTANAIR_SIZE
from nfvo.io.layouts.tum import TUM_CAMERAS, TUM_DEPTH_FACTOR
from nfvo.synth.camera_paths import DEFAULTS, PROFILES, make_path
from nfvo.synth.render import Nuisance, render
from nfvo.synth.scenes import SCENE_KINDS, make_scene
from nfvo.synth.textures import make_bank

TUM_T0 = 1300000000.0  # seconds: TUM-like epoch timestamps
# (fx, fy, cx, cy, width, height) of each layout's real camera (the readers' defaults; KITTI 00-02's P0)
LAYOUT_CAMERAS = {
    "tartanair": (*TARTANAIR_INTRINSICS, *TARTANAIR_SIZE),
    "tum": (*TUM_CAMERAS["freiburg3"][0], 640, 480),
    "kitti": (718.856, 718.856, 607.1928, 185.2157, 1241, 376),
}
KITTI_BASELINE = 0.537  # metres, for the P1 row only
METADATA = SYNTH_METADATA


def layout_camera(layout: str, width: int, height: int) -> Camera:
    """The layout's real camera resampled to ``width`` x ``height``."""
    fx, fy, cx, cy, w, h = LAYOUT_CAMERAS[layout]
    cam = Camera(fx, fy, cx, cy, w, h)
    return cam if (w, h) == (width, height) else cam.resized(width, height)


@dataclass
class SynthResult:
    path: Path
    frames: int
    camera: Camera
    metadata: dict


def _imwrite(path: Path, image: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), image):
        raise OSError(f"cannot write {path}")


def _tum_header(kind: str, name: str) -> str:
    return f"# {kind}\n# file: '{name}'\n"


def _write_frame(root: Path, layout: str, i: int, stamp: float, image: np.ndarray, depth: np.ndarray) -> str:
    """Write frame ``i`` (grey uint8 (H, W) image, float32 (H, W) z-depth in metres, ``stamp`` in seconds);
    returns its TUM timestamp string (unused for other layouts)."""
    if layout == "tartanair":
        _imwrite(root / "image_left" / f"{i:06d}_left.png", np.repeat(image[..., None], 3, axis=2))
        np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", depth.astype(np.float32))
        return ""
    if layout == "tum":
        s = f"{stamp:.6f}"
        _imwrite(root / "rgb" / f"{s}.png", np.repeat(image[..., None], 3, axis=2))
        units = np.where(np.isfinite(depth), np.rint(depth * TUM_DEPTH_FACTOR), 0.0)
        units = np.where(units > 65535, 0.0, units).astype(np.uint16)
        _imwrite(root / "depth" / f"{s}.png", units)
        return s
    _imwrite(root / f"{i:06d}.png", image)
    return ""


def _finish(root: Path, layout: str, cam: Camera, poses: np.ndarray, stamps: np.ndarray, tum_names: list[str],
            name: str, seq: str) -> None:
    """The layout's calibration, timestamp lists and ground truth: ``poses`` (N, 4, 4) camera-to-world in
    metres (camera axes x right, y down, z forward), ``stamps`` (N,) seconds."""
    from nfvo.io.files import atomic_write
    from nfvo.io.trajectory import from_poses, write_trajectory

    if layout == "tartanair":
        write_trajectory(root / "pose_left.txt", from_poses(stamps, poses, "tartanair"), "tartanair")
    elif layout == "tum":
        for fname, kind, folder in (("rgb.txt", "color images", "rgb"), ("depth.txt", "depth maps", "depth")):
            with atomic_write(root / fname) as fh:
                fh.write(_tum_header(kind, name) + "# timestamp filename\n")
                fh.writelines(f"{s} {folder}/{s}.png\n" for s in tum_names)
        gt = root / "groundtruth.txt"
        write_trajectory(gt, from_poses(stamps, poses, "tum"), "tum")
        text = gt.read_text()
        with atomic_write(gt) as fh:
            fh.write(_tum_header("ground truth trajectory", name) + text)
    else:
        seq_dir = root / "sequences" / seq
        K = cam.K
        P0 = np.hstack([K, np.zeros((3, 1))])
        P1 = P0.copy()
        P1[0, 3] = -KITTI_BASELINE * cam.fx
        rows = {"P0": P0, "P1": P1, "P2": P0, "P3": P1, "Tr": np.hstack([np.eye(3), np.zeros((3, 1))])}
        with atomic_write(seq_dir / "calib.txt") as fh:
            fh.writelines(f"{k}: " + " ".join(f"{v:.12e}" for v in m.ravel()) + "\n" for k, m in rows.items())
        with atomic_write(seq_dir / "times.txt") as fh:
            fh.writelines(f"{t:.6e}\n" for t in stamps)
        rel = inverse(poses[0])[None] @ poses  # KITTI ground truth starts at the identity
        rel[0] = np.eye(4)
        write_trajectory(root / "poses" / f"{seq}.txt", from_poses(stamps, rel, "kitti"), "kitti")


def _render_frames(root: Path, layout: str, seq: str, world, bank, cam: Camera, poses: np.ndarray,
                   stamps: np.ndarray, nuisance: Nuisance | None, seed: int, progress) -> list[str]:
    """Render and write every frame into ``root``; returns the TUM timestamp strings of the frames.

    ``poses``: (N, 4, 4) camera-to-world, metres; ``stamps``: (N,) seconds.
    """
    frame_dir = {"tartanair": None, "tum": None, "kitti": root / "sequences" / seq / "image_0"}[layout]
    subdirs = {"tartanair": ["image_left", "depth_left"], "tum": ["rgb", "depth"], "kitti": []}[layout]
    for d in subdirs:
        (root / d).mkdir(parents=True)
    if frame_dir is not None:
        frame_dir.mkdir(parents=True)
    nrng = np.random.default_rng([seed, 0x0F7])
    names = []
    for i in range(len(poses)):
        view = render(world, bank, cam, poses[i])
        img = view.image
        if nuisance is not None:
            g = nuisance.gain ** float(nrng.uniform(-1.0, 1.0))
            img = Nuisance(nuisance.noise, nuisance.blur, g, nuisance.bias * float(nrng.uniform(-1, 1)),
                           nuisance.vignette).apply(img, nrng, True)
        img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        names.append(_write_frame(frame_dir or root, layout, i, stamps[i], img8, view.depth))
        if progress is not None:
            progress(i + 1, len(poses))
    return names


def _metadata(layout: str, profile: str, speed_profile: str, scene: str, frames: int, seed: int, path,
              size: tuple[int, int],
              cam: Camera, speed: float | None, rot_rate: float | None, faces: int, textures: dict,
              nuisance: Nuisance | None) -> dict:
    """What ``nfvo_synth.json`` records: how the sequence was made and its camera (pixels)."""
    return {
        "generator": "nfvo synth", "layout": layout, "profile": profile, "speed_profile": speed_profile,
        "scene": scene, "frames": frames,
        "seed": seed, "fps": path.fps, "width": size[0], "height": size[1],
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
        "speed_m_per_frame": speed if speed is not None else DEFAULTS[profile].speed,
        "rot_rate_deg_per_frame": rot_rate if rot_rate is not None else DEFAULTS[profile].rot_rate,
        "segments": [list(s) for s in path.segments], "faces": faces,
        "textures": textures, "nuisance": vars(nuisance) if nuisance else None,
        "poses": "camera-to-world; world axes x right, y down, z forward (first frame's gravity-aligned axes)",
    }


def synthesize(out: str | os.PathLike, layout: str = "tartanair", *, profile: str = "drone", frames: int = 200,
               size: tuple[int, int] = (640, 480), seed: int = 7, scene: str | None = None,
               speed: float | None = None, rot_rate: float | None = None, speed_profile: str = "constant",
               nuisance: Nuisance | None = None, textures: str | os.PathLike | None = None, force: bool = False, kitti_sequence: str = "00",
               progress: Callable[[int, int], None] | None = None) -> SynthResult:
    """Render a synthetic sequence and write it at ``out`` in ``layout``.

    Args:
        out: output folder; refused when it exists and is not empty unless ``force``.
        layout: ``tartanair``, ``tum`` or ``kitti``.
        profile: camera motion profile (``driving``, ``handheld``, ``drone``); ``scene`` defaults by profile.
        size: (width, height) pixels.
        speed, rot_rate: metres/frame and degrees/frame (profile defaults when None).
        speed_profile: ``constant`` or ``stop-and-go`` (stops and tenfold speed changes within the sequence,
            :func:`nfvo.synth.camera_paths.stop_and_go`).
        nuisance: photometric nuisances (noise, blur, vignetting each frame; exposure ``gain`` varies per frame
            between 1/gain and gain).
        textures: a folder of real images to crop textures from (see
            :func:`nfvo.synth.textures.real_image_paths`); None: procedural textures only, the same output on
            every machine.
        progress: called with (frames done, total) after each frame.
    Raises:
        InputError: bad arguments, a ``textures`` folder without images, or an existing non-empty ``out``
            without ``force``.
    """
    if layout not in LAYOUTS:
        raise InputError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    if profile not in PROFILES:
        raise InputError(f"unknown profile {profile!r}; choose one of {', '.join(PROFILES)}")
    scene = scene or DEFAULTS[profile].scene
    if scene not in SCENE_KINDS:
        raise InputError(f"unknown scene {scene!r}; choose one of {', '.join(SCENE_KINDS)}")
    if frames < 2:
        raise InputError(f"`frames` must be at least 2, got {frames}")
    width, height = size
    if width < 16 or height < 16:
        raise InputError(f"`size` must be at least 16x16, got {width}x{height}")
    out = Path(out)
    refuse_non_empty(out, force)
    if speed_profile not in SPEED_PROFILES:
        raise InputError(f"unknown `speed_profile` {speed_profile!r}; choose one of {', '.join(SPEED_PROFILES)}")
    path = make_path(profile, frames, seed, speed=speed, rot_rate=rot_rate, speed_profile=speed_profile)
    rng = np.random.default_rng([seed, 0x5CE])
    bank = make_bank(seed, data_dir=textures)
    world = make_scene(scene, path.poses[:, :3, 3], rng, len(bank), path.focus)
    cam = layout_camera(layout, width, height)
    stamps = path.timestamps + (TUM_T0 if layout == "tum" else 0.0)
    if layout == "tum":
        stamps = np.round(stamps, 6)
    meta = _metadata(layout, profile, speed_profile, scene, frames, seed, path, size, cam, speed, rot_rate, len(world),
                     bank.metadata(), nuisance)
    with atomic_folder(out, force) as tmp:
        names = _render_frames(tmp, layout, kitti_sequence, world, bank, cam, path.poses, stamps, nuisance, seed,
                               progress)
        _finish(tmp, layout, cam, path.poses, stamps, names, f"nfvo-synth-{profile}-{scene}-seed{seed}",
                kitti_sequence)
        (tmp / METADATA).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return SynthResult(out, frames, cam, meta)
