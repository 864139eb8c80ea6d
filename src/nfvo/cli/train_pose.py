"""``nfvo train pose``: supervised training and self-supervised refinement of the CPU-fast PoseNet (added to the
``nfvo train`` group)."""

from __future__ import annotations

import click

from nfvo.choices import FLOW_METHODS
from nfvo.cli._common import err_console, print_json
from nfvo.cli.train import run_options, train


@train.command("pose")
@click.option("--stage", type=click.Choice(["supervised", "refine"]), default="supervised", show_default=True,
              help="supervised: ||V - V~||^2 + lambda ||Omega - Omega~||^2 on synthetic + --real training pairs. "
                   "refine: the paper's self-supervised bi-level stage from --init-weights (the cheirality layer "
                   "solved per batch from PoseNet's pose; the normal-flow residual of PoseNet's pose under the "
                   "layer's depth back-propagated into PoseNet; no ground truth in the loss).")
@click.option("--init-weights", type=click.Path(exists=True, dir_okay=False), default=None,
              help="--stage refine: the supervised checkpoint to refine [default: shipped].")
@click.option("--pixels", type=click.IntRange(min=100), default=800, show_default=True,
              help="--stage refine: pixels per pair for the layer and the loss.")
@run_options("runs/pose", "Run folder: posenet.pt (the model) and log.csv (loss per epoch).",
             "TartanAir-layout folder with poses (P000): its --train-frames are added to the data.", (0, 80),
             "Frames [A, B) of --real used for training (never the validation frames 80-99).")
@click.option("--synth-pairs", type=click.IntRange(min=0), default=None,
              help="Synthetic pairs rendered on the fly (nfvo.synth) [default: 1500 supervised, 500 refine].")
@click.option("--flow", type=click.Choice(FLOW_METHODS), default="dis-medium",
              show_default=True, help="Normal-flow method that makes the network's input.")
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="[default: 30 supervised, 6 refine]")
@click.option("--batch", type=click.IntRange(min=1), default=32, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="[default: 1e-3 supervised, 1e-4 refine]")
@click.option("--minutes", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Stop after this many minutes of training epochs.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary instead of log lines.")
def train_pose(stage, init_weights, pixels, run_dir, real, train_frames, textures, synth_pairs, flow, epochs, batch, lr, minutes,
               seed, threads, as_json) -> None:
    """Train PoseNet (the nfnet design: small CNN on calibrated normal flow + coordinates)."""
    import sys

    from nfvo.errors import NfvoError
    from nfvo.pose.train import PoseTrainConfig, RefineConfig, refine_posenet, train_posenet

    refine = stage == "refine"
    if synth_pairs is None:
        synth_pairs = 500 if refine else 1500
    epochs = epochs or (6 if refine else 30)
    lr = lr or (1e-4 if refine else 1e-3)
    if init_weights and not refine:
        raise NfvoError("--init-weights applies to --stage refine only")

    if real and train_frames[1] > 80 and "P000" in str(real):
        raise NfvoError("--train-frames reach into P000's validation frames (80-99); use frames below 80")
    if not real and synth_pairs == 0:
        raise NfvoError("no training data: pass --real or --synth-pairs > 0")
    meta = {"command": "nfvo " + " ".join(sys.argv[1:]), "stage": stage}
    log = (lambda s: None) if as_json else (lambda s: err_console().print(s, highlight=False))
    if refine:
        from nfvo.pose.posenet import load_posenet

        load_posenet(init_weights)  # a bad checkpoint fails before the data are built
        rcfg = RefineConfig(init_weights=init_weights, synth_pairs=synth_pairs, real=real, textures=textures,
                            train_frames=tuple(train_frames), flow=flow, pixels=pixels, epochs=epochs, batch=batch,
                            lr=lr, seed=seed, threads=threads, max_minutes=minutes, meta=meta)
        result = refine_posenet(rcfg, run_dir, log=log)
    else:
        cfg = PoseTrainConfig(synth_pairs=synth_pairs, real=real, textures=textures, train_frames=tuple(train_frames),
                              flow=flow,
                              epochs=epochs, batch=batch, lr=lr, seed=seed, threads=threads, max_minutes=minutes,
                              meta=meta)
        result = train_posenet(cfg, run_dir, log=log)
    summary = {"checkpoint": str(result.checkpoint), "epochs": result.epochs, "wall_s": round(result.wall_s, 1),
               "train_loss": result.train_loss, "log": str(result.log)}
    if as_json:
        print_json(summary)
    else:
        err_console().print(f"{result.epochs} epochs in {result.wall_s / 60:.1f} min: {result.checkpoint}")


COMMANDS: list = []
