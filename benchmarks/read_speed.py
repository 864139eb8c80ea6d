"""Frames per second of reading a sequence: decode + grayscale float32 + resize, nfvo against a plain cv2 loop.

The peer is what a user would write: ``for p in sorted(paths): cv2.imread -> cvtColor -> float32 -> resize``,
one thread. nfvo iterates ``open_sequence(..., resize=W)`` (background decoding threads, prefetch), which
also keeps the resized colour image. Files are read once before timing (warm page cache, as in a run that
has just listed them); each figure is the median of ``--repeats`` passes over all frames, the readers
taking turns within each pass.

    python benchmarks/read_speed.py [PATH] [--resize 320] [--repeats 5]

PATH defaults to ../shared/data/tartanair/P000 (100 PNGs, 640x480 RGB). Goal: >= 200 frames/s on 2 cores.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import click
import cv2
import numpy as np

from nfvo.io.sequences import open_sequence

DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tartanair" / "P000"


def _peer(paths: list[str], size: tuple[int, int]) -> int:
    n = 0
    for p in paths:
        img = cv2.imread(p, cv2.IMREAD_COLOR)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
        cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        n += 1
    return n


def _nfvo(seq, workers: int, depth: bool) -> int:
    n = 0
    for frame in seq.frames(workers=workers, depth=depth):
        assert frame.gray.dtype == np.float32
        n += 1
    return n


def _rates(methods: dict, repeats: int) -> dict:
    """Median frames/s of each method; the methods take turns within each repeat, so load drift hits all alike."""
    rates: dict = {name: [] for name in methods}
    for _ in range(repeats):
        for name, fn in methods.items():
            t0 = time.perf_counter()
            n = fn()
            rates[name].append(n / (time.perf_counter() - t0))
    return {name: statistics.median(r) for name, r in rates.items()}


@click.command()
@click.argument("path", type=click.Path(exists=True), default=str(DEFAULT))
@click.option("--resize", type=int, default=320, show_default=True, help="Output width in pixels.")
@click.option("--repeats", type=int, default=5, show_default=True)
def main(path: str, resize: int, repeats: int) -> None:
    from rich.console import Console
    from rich.table import Table

    seq = open_sequence(path, resize=resize)
    size = (seq.camera.width, seq.camera.height)
    paths = [f.path for f in seq.frames(workers=1, depth=False)]  # also warms the page cache
    for p in paths:
        Path(p).read_bytes()
    peer_name = "plain cv2.imread loop (peer, 1 thread)"
    methods = {peer_name: lambda: _peer(paths, size)}
    for workers in (1, 2, 3):
        methods[f"nfvo Sequence, {workers} decoding thread(s)"] = lambda w=workers: _nfvo(seq, w, depth=False)
    if seq.has_depth:
        methods["nfvo Sequence, 2 threads, with depth"] = lambda: _nfvo(seq, 2, depth=True)
    rates = _rates(methods, repeats)
    peer = rates[peer_name]

    src = f"{seq.source_size[0]}x{seq.source_size[1]}"
    table = Table(title=f"read + gray + resize {src} -> {size[0]}x{size[1]}, {len(paths)} frames of {path} "
                        f"(cv2 threads {cv2.getNumThreads()}, median of {repeats})")
    table.add_column("reader")
    table.add_column("frames/s", justify="right")
    table.add_column("ms/frame", justify="right")
    table.add_column("vs peer", justify="right")
    for name, rate in rates.items():
        table.add_row(name, f"{rate:.0f}", f"{1000 / rate:.2f}", f"{rate / peer:.2f}x")
    Console().print(table)


if __name__ == "__main__":
    main()
