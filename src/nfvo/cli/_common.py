"""Output helpers shared by the command modules: rich consoles, JSON, warnings, progress.

Outside a terminal (CI logs, nohup, a pipe) nothing is hard-wrapped and progress is a plain line every few
seconds or every tenth of the work, never a bar drawn only at the end.
"""

from __future__ import annotations

import contextlib
import json
import math
import time

import click

_console = None
_err_console = None
UNBOUNDED_WIDTH = 10_000  # columns of the stdout console outside a terminal (tables then take their natural width)


def console():
    """The rich console on stdout (created on first use). Outside a terminal it is as wide as what it prints:
    a table keeps its natural width, so a pipe or a CI log gets whole rows, not rows split at 80 columns."""
    global _console
    if _console is None:
        from rich.console import Console

        _console = Console(soft_wrap=True, highlight=False)
        if not _console.is_terminal:
            _console = Console(soft_wrap=True, highlight=False, width=UNBOUNDED_WIDTH)
    return _console


def err_console():
    """The rich console on stderr, for progress bars and warnings."""
    global _err_console
    if _err_console is None:
        from rich.console import Console

        _err_console = Console(stderr=True, soft_wrap=True, highlight=False)
    return _err_console


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        return _clean(obj.item())
    return obj


def print_json(obj) -> None:
    """One JSON object on stdout (non-finite floats become null, numpy scalars become Python numbers)."""
    click.echo(json.dumps(_clean(obj)))


def warn(message: str) -> None:
    """One warning line on stderr (library parameters in backticks shown as their flags, as errors are)."""
    from nfvo.errors import as_flags

    click.echo(f"nfvo: warning: {as_flags(message)}", err=True)


class _PlainProgress:
    """Progress as plain lines on stderr: at most one every ``every_s`` seconds or tenth of the total."""

    def __init__(self, label: str, total: int, unit: str, every_s: float = 5.0):
        self.label, self.total, self.unit, self.every_s = label, total, unit, every_s
        self.t0 = self.last_t = time.perf_counter()
        self.last_done = 0

    def update(self, done: int, info: str = "") -> None:
        now = time.perf_counter()
        step = max(1, self.total // 10)
        if done < self.total and now - self.last_t < self.every_s and done - self.last_done < step:
            return
        rate = done / (now - self.t0) if now > self.t0 else float("nan")
        extra = f", {info}" if info else ""
        click.echo(f"{self.label}: {done}/{self.total} {self.unit}, {rate:.1f} {self.unit}/s{extra}", err=True)
        self.last_t, self.last_done = now, done


class _BarProgress:
    def __init__(self, progress, task):
        self.progress, self.task = progress, task

    def update(self, done: int, info: str = "") -> None:
        speed = self.progress.tasks[0].speed
        self.progress.update(self.task, completed=done, fps=f"{speed:.1f}" if speed else "-", info=info)


@contextlib.contextmanager
def progress(label: str, total: int, enabled: bool = True, unit: str = "frames", transient: bool = True):
    """A progress reporter with ``update(done, info="")``, ``done`` of ``total`` ``unit``: a bar on a terminal
    (gone at the end when ``transient``), plain lines elsewhere, nothing when not ``enabled`` (e.g. under
    ``--json``). Every long command reports through it."""
    if not enabled:
        yield _Silent()
        return
    if not err_console().is_terminal:
        yield _PlainProgress(label, total, unit)
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(label, BarColumn(), MofNCompleteColumn(), TextColumn(f"{{task.fields[fps]}} {unit}/s"),
                  TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=err_console(),
                  transient=transient) as bar:
        yield _BarProgress(bar, bar.add_task(label, total=total, fps="-", info=""))


class _Silent:
    def update(self, done: int, info: str = "") -> None:
        pass
