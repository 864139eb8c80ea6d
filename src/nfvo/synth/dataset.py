"""An endless, deterministic training set of rendered frame pairs with all ground truth (nothing on disk).

``SynthPairs`` is ``torch.utils.data.Dataset``-compatible (``__len__`` / ``__getitem__``) without importing
torch: items are dicts of numpy arrays, which the default collate turns into tensors. Item ``i`` depends only
on (seed, i, whether real-image textures are present): pairs come in groups of ``pairs_per_scene`` sharing a
scene and a camera path, so a worker re-renders a cached scene rather than building one per item.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nfvo.geometry.camera import Camera
from nfvo.synth.camera_paths import DEFAULTS, PROFILES, make_path
from nfvo.synth.render import Nuisance, Pair, render_pair
from nfvo.synth.scenes import make_scene
from nfvo.synth.textures import TextureBank, make_bank, real_image_paths

PROFILE_SCENES = {"driving": ("canyon",), "handheld": ("desk", "room"), "drone": ("clutter", "room", "corridor")}
PATH_FRAMES = 64


class SynthPairs:
    """Rendered pairs (i, i+1) of random scenes, each with exact depth, flow, normal flow, masks and pose.

    Args:
        length: number of items.
        size: (width, height) of every item (so batches stack).
        profiles: motion profiles drawn uniformly per scene.
        seed: dataset seed.
        pairs_per_scene: consecutive items sharing one scene.
        fov: (min, max) horizontal field of view in degrees, drawn per scene.
        motion_scale: (min, max) factor on the profile's default speed and rotation rate, log-uniform per scene,
            so image motion spans sub-pixel to tens of pixels.
        nuisance: strength of random photometric nuisances (0 = clean images).
        data_dir: a folder of real images to crop textures from (:func:`nfvo.synth.textures.real_image_paths`);
            None: procedural textures only, the same pairs on every machine.
        model: ``discrete`` (exact flow between the renders) or ``instantaneous`` (the paper's motion field).

    Items (``__getitem__``): a dict of numpy arrays — image0, image1 (H, W) float32 grey 0-255; depth0, depth1
    (H, W) float32 metres; flow, normal_flow (H, W, 2) float32 pixels; grad (H, W, 2) grey levels/px of image0;
    valid, grad_mask, eval_mask (H, W) bool; T_rel (4, 4), V (3,) metres/frame, Omega (3,) rad/frame (camera
    frame of image0); K (3, 3).
    """

    def __init__(self, length: int = 100_000, size: tuple[int, int] = (320, 240), *,
                 profiles: tuple[str, ...] = PROFILES, seed: int = 0, pairs_per_scene: int = 16,
                 fov: tuple[float, float] = (60.0, 95.0), motion_scale: tuple[float, float] = (0.3, 2.0),
                 nuisance: float = 0.5, data_dir: str | os.PathLike | None = None, model: str = "discrete",
                 bank_size: int = 24):
        unknown = set(profiles) - set(PROFILES)
        if unknown:
            raise ValueError(f"unknown profiles {sorted(unknown)}; choose from {PROFILES}")
        self.length = int(length)
        self.size = (int(size[0]), int(size[1]))
        self.profiles = tuple(profiles)
        self.seed = int(seed)
        self.pairs_per_scene = int(pairs_per_scene)
        self.fov = fov
        self.motion_scale = motion_scale
        self.nuisance = float(nuisance)
        self.data_dir = Path(data_dir) if data_dir else None
        real_image_paths(self.data_dir)  # a textures folder without images fails here, before any training
        self.model = model
        self.bank_size = bank_size
        self._bank: TextureBank | None = None
        self._scene_cache: tuple[int, tuple] | None = None

    def __len__(self) -> int:
        return self.length

    @property
    def bank(self) -> TextureBank:
        if self._bank is None:
            self._bank = make_bank(self.seed, self.bank_size, data_dir=self.data_dir)
        return self._bank

    @property
    def metadata(self) -> dict:
        """What the items depend on (record it with a trained model)."""
        return {"seed": self.seed, "size": self.size, "profiles": self.profiles, "model": self.model,
                "pairs_per_scene": self.pairs_per_scene, "nuisance": self.nuisance,
                "textures": self.bank.metadata()}

    def _scene(self, sid: int):
        if self._scene_cache is not None and self._scene_cache[0] == sid:
            return self._scene_cache[1]
        rng = np.random.default_rng([self.seed, sid, 0x5C])
        profile = self.profiles[int(rng.integers(len(self.profiles)))]
        kind = PROFILE_SCENES[profile][int(rng.integers(len(PROFILE_SCENES[profile])))]
        scale = float(np.exp(rng.uniform(*np.log(self.motion_scale))))
        rot_scale = float(np.exp(rng.uniform(*np.log(self.motion_scale))))
        d = DEFAULTS[profile]
        path = make_path(profile, PATH_FRAMES, rng, speed=d.speed * scale, rot_rate=d.rot_rate * rot_scale)
        scene = make_scene(kind, path.poses[:, :3, 3], rng, len(self.bank), path.focus)
        w, h = self.size
        camera = Camera.from_fov(float(rng.uniform(*self.fov)), w, h)
        value = (scene, path, camera, profile)
        self._scene_cache = (sid, value)
        return value

    def pair(self, index: int) -> Pair:
        """Item ``index`` as a :class:`~nfvo.synth.render.Pair` (with the camera and metadata)."""
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} pairs")
        scene, path, camera, profile = self._scene(index // self.pairs_per_scene)
        rng = np.random.default_rng([self.seed, index, 0x1A])
        k = int(rng.integers(PATH_FRAMES - 1))
        nuisance = Nuisance.random(rng, self.nuisance) if self.nuisance > 0 else None
        pair = render_pair(scene, self.bank, camera, path.poses[k], path.poses[k + 1], nuisance=nuisance,
                           rng=rng, model=self.model)
        pair.meta.update(index=index, profile=profile, frame=k, segment=next(
            (kind for a, b, kind in path.segments if a <= k < b), "moving"))
        return pair

    def __getitem__(self, index: int) -> dict:
        return self.pair(int(index)).as_dict()
