"""``nfvo synth OUT``: render a synthetic sequence with exact depth and poses in a real dataset's layout."""

from __future__ import annotations

import re

import click

from nfvo.choices import PROFILES, SCENE_KINDS, SPEED_PROFILES, SYNTH_LAYOUTS
from nfvo.cli._common import console, print_json, progress
from nfvo.errors import InputError


def _size(value: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
    if not m:
        raise InputError(f"--size must look like 640x480, got {value!r}")
    return int(m.group(1)), int(m.group(2))


def _guard(out: str, textures: str | None) -> None:
    """Refuse an OUT that holds, or lies inside, the folder the textures are read from (replacing it deletes it)."""
    from nfvo.cli._outputs import guard_outputs
    from nfvo.io.safety import Inputs

    inputs = Inputs()
    inputs.add_folder(textures, "the --textures folder")
    guard_outputs({"out": out}, inputs, folders=("out",))


@click.command()
@click.argument("out", type=click.Path())
@click.option("--layout", type=click.Choice(SYNTH_LAYOUTS), default="tartanair", show_default=True,
              help="On-disk layout to write.")
@click.option("--profile", type=click.Choice(PROFILES), default="drone", show_default=True,
              help="Camera motion: driving (KITTI-like), handheld (TUM-like), drone (TartanAir-like).")
@click.option("--scene", type=click.Choice(SCENE_KINDS), default=None,
              help="Scene kind [default: canyon for driving, desk for handheld, clutter for drone].")
@click.option("--frames", type=click.IntRange(min=2), default=200, show_default=True)
@click.option("--size", "size_text", default="640x480", show_default=True, help="WIDTHxHEIGHT in pixels.")
@click.option("--seed", type=int, default=7, show_default=True, help="Same seed, same bytes.")
@click.option("--speed", type=click.FloatRange(min=0), default=None,
              help="Translation while moving, metres/frame [profile default].")
@click.option("--rot-rate", type=click.FloatRange(min=0), default=None,
              help="Rotation rate, degrees/frame [profile default].")
@click.option("--speed-profile", type=click.Choice(SPEED_PROFILES), default="constant", show_default=True,
              help="stop-and-go: the speed stops and changes tenfold within the sequence (for testing scale).")
@click.option("--noise", type=click.FloatRange(min=0), default=0.0, help="Gaussian image noise, grey levels.")
@click.option("--blur", type=click.FloatRange(min=0), default=0.0, help="Extra Gaussian blur sigma, pixels.")
@click.option("--exposure", type=click.FloatRange(min=1), default=1.0,
              help="Per-frame exposure gain varies in [1/E, E].")
@click.option("--vignette", type=click.FloatRange(0, 1), default=0.0, help="Darkening at the corners (0-1).")
@click.option("--textures", "textures", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Also crop textures from the real images of DIR (a folder of PNG/JPEG images, or a data "
                   "folder with tartanair/P000, kitti/s1, euroc/micro: their training frames only). "
                   "Default: procedural textures only, the same bytes on every machine.")
@click.option("--kitti-sequence", default="00", show_default=True, help="KITTI sequence number XX.")
@click.option("--force", is_flag=True, help="Replace OUT if it exists and is not empty.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (the metadata) instead of a table.")
def synth(out: str, layout: str, profile: str, scene: str | None, frames: int, size_text: str, seed: int,
          speed: float | None, rot_rate: float | None, speed_profile: str, noise: float, blur: float, exposure: float,
          vignette: float, textures: str | None, kitti_sequence: str, force: bool, as_json: bool) -> None:
    """Render a synthetic sequence into OUT with exact depth and camera poses.

    OUT gets the real dataset's layout (TartanAir, TUM RGB-D or KITTI odometry) plus nfvo_synth.json
    (seed, camera, the real-image textures used, if any), so `nfvo info` and every reader can read it back.
    The folder appears only when complete (missing parents are created).
    """
    from nfvo.synth.layouts import METADATA, synthesize
    from nfvo.synth.render import Nuisance
    if not re.fullmatch(r"\d{2}", kitti_sequence):
        raise InputError(f"--kitti-sequence must be two digits like 00, got {kitti_sequence!r}")
    _guard(out, textures)
    nuisance = None
    if noise or blur or exposure != 1.0 or vignette:
        nuisance = Nuisance(noise=noise, blur=blur, gain=exposure, bias=0.0, vignette=vignette)

    with progress("rendering", frames, enabled=not as_json) as bar:
        result = synthesize(out, layout, profile=profile, frames=frames, size=_size(size_text), seed=seed,
                            scene=scene, speed=speed, rot_rate=rot_rate, speed_profile=speed_profile,
                            nuisance=nuisance, textures=textures,
                            force=force, kitti_sequence=kitti_sequence,
                            progress=lambda done, total: bar.update(done))
    seq_path = result.path / "sequences" / kitti_sequence if layout == "kitti" else result.path
    read_cmd = f"nfvo info {seq_path}"
    meta = dict(result.metadata, path=str(result.path), sequence_path=str(seq_path), read_with=read_cmd)
    if as_json:
        print_json(meta)
        return
    from rich.table import Table

    cam = meta["camera"]
    table = Table(title=str(result.path), show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key, value in [
        ("layout", layout), ("profile / scene", f"{profile} / {meta['scene']}"),
        ("frames", f"{frames} at {meta['fps']:g} Hz"), ("size", f"{meta['width']} x {meta['height']}"),
        ("intrinsics", f"fx {cam['fx']:.3f}  fy {cam['fy']:.3f}  cx {cam['cx']:.3f}  cy {cam['cy']:.3f}"),
        ("textures", "procedural + real-image crops" if meta["textures"]["real_images"] else "procedural"),
        ("seed", str(seed)), ("metadata", str(result.path / METADATA)), ("read it with", read_cmd),
    ]:
        table.add_row(key, value)
    console().print(table)


COMMANDS = [synth]
