"""Shared fixtures: where the real data lives, a skip marker for tests that need it, and the shipped example."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
EXAMPLE = ROOT / "examples" / "tartanair_p000_val"  # 20 TartanAir P000 frames at 320x240, with their poses
EXAMPLE_CALIB = {"fx": 160, "fy": 160, "cx": 159.75, "cy": 119.75}  # the example's intrinsics


def example_images(n: int | None = None) -> list[np.ndarray]:
    """The example's first ``n`` frames (all when None), BGR uint8."""
    import cv2

    return [cv2.imread(str(p)) for p in sorted((EXAMPLE / "image_left").glob("*.png"))[:n]]


def write_frames(folder: Path, images) -> Path:
    """A plain image folder ``folder`` of ``images`` as 000000.png, 000001.png, ..."""
    import cv2

    folder.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"{i:06d}.png"), img)
    return folder


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data; the calling test is skipped when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    return path


@pytest.fixture
def shared_data():
    return shared_path


def sinusoid_texture(shift=(0.0, 0.0), h=64, w=80, seed=0, waves=10, k_range=(0.03, 0.1), amp_range=(6, 14)):
    """Grey image (H, W) float64, 128 plus random plane waves sampled at (u - du, v - dv): a smooth texture whose
    ``shift`` is an exact sub-pixel translation (the image content moves by +shift pixels)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = u - shift[0], v - shift[1]
    img = np.full((h, w), 128.0)
    for _ in range(waves):
        k = rng.uniform(*k_range) * np.array([np.cos(a := rng.uniform(0, np.pi)), np.sin(a)])
        img += rng.uniform(*amp_range) * np.sin(2 * np.pi * (k[0] * u + k[1] * v) + rng.uniform(0, 2 * np.pi))
    return img


def interrupted_then_resumed(seq, config, tmp_path, at: int):
    """Track ``seq`` whole, then again killed (Ctrl-C) after ``at`` poses and resumed: (full run's summary,
    resumed run's summary, full bytes, resumed bytes)."""
    from nfvo.pipeline.track import track

    full, killed = tmp_path / "full.txt", tmp_path / "killed.txt"
    full_summary = track(seq, full, config)

    def die(pose, done):
        if done == at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        track(seq, killed, config, on_pose=die)
    assert not killed.exists() and (tmp_path / "killed.txt.partial").exists()
    summary = track(seq, killed, config, resume=True)
    return full_summary, summary, full.read_bytes(), killed.read_bytes()
