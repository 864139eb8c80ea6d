"""``nfvo train ...``: training of nfvo's networks. ``train nflow`` trains NFlowNet; other models add commands."""

from __future__ import annotations

import click

from nfvo.cli._common import err_console, print_json, progress

REAL_WITH_DEPTH = "TartanAir-layout folder with depth and poses (ground truth from depth + pose)."


@click.group()
def train() -> None:
    """Train nfvo's networks (CPU is fine; a GPU is used when present)."""


def run_options(out: str, out_help: str, real_help: str, train_frames: tuple[int, int], frames_help: str):
    """The --out (run folder), --real (a sequence with ground truth), --train-frames and --textures options of
    every ``nfvo train`` command, with each command's defaults and help."""
    options = [
        click.option("--out", "run_dir", type=click.Path(file_okay=False), default=out, show_default=True,
                     help=out_help),
        click.option("--real", type=click.Path(exists=True, file_okay=False), default=None, help=real_help),
        click.option("--train-frames", type=(int, int), default=train_frames, show_default=True, help=frames_help),
        click.option("--textures", type=click.Path(exists=True, file_okay=False), default=None, metavar="DIR",
                     help="Crop the synthetic pairs' textures from the real images of DIR (a folder of images, or "
                          "a data folder with tartanair/P000, kitti/s1, euroc/micro: their training frames only) "
                          "[default: procedural textures only]. The shipped models used the project's data folder."),
    ]

    def apply(command):
        for option in reversed(options):
            command = option(command)
        return command

    return apply


@train.command("nflow")
@run_options("runs/nflow", "Run folder: last.pt (resumable state), log.csv (loss per step), nflownet.pt (the model).",
             REAL_WITH_DEPTH, (0, 80), "Frames [A, B) of --real used for training (pairs with both frames inside).")
@click.option("--val-frames", type=(int, int), default=(80, 100), show_default=True,
              help="Frames [A, B) of --real used only to report validation PEE.")
@click.option("--synth-fraction", type=click.FloatRange(0.0, 1.0), default=None,
              help="Share of synthetic pairs per batch (default 0.5 with --real, 1.0 without).")
@click.option("--steps", type=click.IntRange(min=1), default=4000, show_default=True)
@click.option("--minutes", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Stop after this many minutes of this invocation (state saved; --resume continues).")
@click.option("--batch", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0.0, min_open=True), default=3e-4, show_default=True)
@click.option("--crop", type=(int, int), default=(192, 256), show_default=True, help="Training crop H W (px).")
@click.option("--init", type=click.Choice(["dis", "zero"]), default="dis", show_default=True,
              help="dis: refine an OpenCV DIS flow (shipped design); zero: images only (the paper's setting).")
@click.option("--nll-weight", type=click.FloatRange(min=0.0), default=0.1, show_default=True,
              help="Weight of the Laplace NLL that trains the error (confidence) head.")
@click.option("--val-every", type=click.IntRange(min=1), default=250, show_default=True,
              help="Steps between validation PEE figures (logged in log.csv).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary instead of a progress bar.")
def train_nflow(run_dir, real, train_frames, textures, val_frames, synth_fraction, steps, minutes, batch, lr, crop, init,
                nll_weight, val_every, seed, threads, resume, as_json) -> None:
    """Train NFlowNet on synthetic pairs (made on the fly) and, with --real, real pairs.

    Validation PEE (pixels, the protocol of docs/EVALUATION.md) on --val-frames is logged every --val-every steps.
    The learning rate decays to zero over --steps (half cosine).
    """
    import sys

    from nfvo.errors import NfvoError
    from nfvo.flow.train import TrainConfig, train_nflownet

    if train_frames[0] < val_frames[1] and val_frames[0] < train_frames[1]:
        raise NfvoError(f"--train-frames {train_frames} overlap --val-frames {val_frames}")
    if synth_fraction is None:
        synth_fraction = 0.5 if real else 1.0
    if not real and synth_fraction < 1.0:
        raise NfvoError("--synth-fraction below 1 needs --real")
    cfg = TrainConfig(steps=steps, batch=batch, lr=lr, crop=tuple(crop), seed=seed, real=real, textures=textures,
                      train_frames=tuple(train_frames), val_frames=tuple(val_frames),
                      synth_fraction=synth_fraction, init=init, nll_weight=nll_weight, max_minutes=minutes, val_every=val_every,
                      threads=threads, meta={"command": "nfvo " + " ".join(sys.argv[1:])})
    with progress("train nflow", steps, enabled=not as_json, unit="steps", transient=False) as bar:

        def on_progress(step, total, m):
            val = f"  val PEE {m['val_pee']:.3f}" if m.get("val_pee") is not None else ""
            bar.update(step, f"PEE {m['pee']:.3f}{val}")

        result = train_nflownet(cfg, run_dir, resume=resume, on_progress=on_progress)
    summary = {"checkpoint": str(result.checkpoint), "steps": result.steps, "wall_s": round(result.wall_s, 1),
               "val_pee": result.val_pee, "log": str(result.log)}
    if as_json:
        print_json(summary)
    else:
        val = f", validation PEE {result.val_pee:.3f} px" if result.val_pee is not None else ""
        err_console().print(f"{result.steps} steps in {result.wall_s / 60:.1f} min{val}: {result.checkpoint}")


COMMANDS = [train]
