"""Output helpers shared by the command modules: rich consoles, JSON, warnings."""

from __future__ import annotations

import json
import math

import click

_console = None
_err_console = None


def console():
    """The rich console on stdout (created on first use)."""
    global _console
    if _console is None:
        from rich.console import Console

        _console = Console()
    return _console


def err_console():
    """The rich console on stderr, for progress bars and warnings."""
    global _err_console
    if _err_console is None:
        from rich.console import Console

        _err_console = Console(stderr=True)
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
    """One warning line on stderr."""
    click.echo(f"nfvo: warning: {message}", err=True)
