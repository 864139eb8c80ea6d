"""``nfvo train confidence``: train the per-pixel normal-flow confidence scorer for external flows.

Registers itself on the ``train`` group of :mod:`nfvo.cli.train` (this module exports no top-level command).
"""

from __future__ import annotations

import click

from nfvo.cli._common import err_console, print_json
from nfvo.cli.train import REAL_WITH_DEPTH, run_options, train
from nfvo.flow.registry import scorable_methods


@train.command("confidence")
@run_options("runs/confidence", "Run folder: confidence.pt (the scorer) and log.csv (loss per step).",
             REAL_WITH_DEPTH, (0, 64), "Frames [A, B) of --real to train on.")
@click.option("--calib-frames", type=(int, int), default=(64, 80), show_default=True,
              help="Frames [A, B) of --real held out for the calibration (expected error in px).")
@click.option("--synth-pairs", type=click.IntRange(min=0), default=64, show_default=True,
              help="Rendered 320x240 pairs with exact ground truth added to the training set.")
@click.option("--source", "sources", type=click.Choice(scorable_methods()), multiple=True,
              help="Optical-flow methods whose errors it learns (repeatable; default all of them).")
@click.option("--steps", type=click.IntRange(min=1), default=3000, show_default=True)
@click.option("--minutes", type=click.FloatRange(min=0.0, min_open=True), default=12.0, show_default=True,
              help="Stop the optimisation after this many minutes.")
@click.option("--batch", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0.0, min_open=True), default=2e-3, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary.")
def train_confidence_cmd(run_dir, real, train_frames, textures, calib_frames, synth_pairs, sources, steps, minutes, batch,
                         lr, seed, threads, as_json) -> None:
    """Train the confidence scorer (Laplace NLL of the normal-flow error) and calibrate it on held-out frames.

    Without --real only synthetic pairs are used and the scorer stays uncalibrated (expected error = raw b).
    """
    import sys
    from pathlib import Path

    from nfvo.errors import NfvoError
    from nfvo.flow.confidence.train import ConfidenceTrainConfig, train_confidence

    if real and train_frames[0] < calib_frames[1] and calib_frames[0] < train_frames[1]:
        raise NfvoError(f"--train-frames {train_frames} overlap --calib-frames {calib_frames}")
    if not real and synth_pairs == 0:
        raise NfvoError("nothing to train on: give --real or --synth-pairs > 0")
    cfg = ConfidenceTrainConfig(real=real, textures=textures, train_frames=tuple(train_frames), calib_frames=tuple(calib_frames),
                                synth_pairs=synth_pairs, sources=tuple(sources) or ConfidenceTrainConfig.sources,
                                steps=steps, max_minutes=minutes, batch=batch, lr=lr, seed=seed, threads=threads,
                                meta={"command": "nfvo " + " ".join(sys.argv[1:])})
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    err_console().print(f"train confidence: preparing crops of {len(cfg.sources)} flow sources ...")
    result = train_confidence(cfg, out / "confidence.pt", out / "log.csv")
    summary = {"checkpoint": str(result.checkpoint), "steps": result.steps, "wall_s": round(result.wall_s, 1),
               "calibration_ause": result.calibration_ause}
    if as_json:
        print_json(summary)
    else:
        err_console().print(f"{result.steps} steps in {result.wall_s / 60:.1f} min: {result.checkpoint}")
        for src, a in result.calibration_ause.items():
            err_console().print(f"  {src}: AUSE learned {a['learned']:.3f} px, forward-backward "
                                f"{a['forward-backward']:.3f}, gradient {a['gradient']:.3f}")


train.add_command(train_confidence_cmd)
COMMANDS: list = []
