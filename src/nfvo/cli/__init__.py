"""The command line: a click group whose subcommands each live in a module of this package.

This package is the only place that prints or chooses exit codes: 0 success, 1 a CI gate failed
(e.g. ``--max-ate``), 2 bad input or usage (one line on stderr, no traceback, nothing half-written).
Command modules import torch/OpenCV inside the command functions, so ``nfvo eval`` and ``nfvo info``
start fast.
"""

from __future__ import annotations

import sys

import click

from nfvo import __version__
from nfvo.errors import NfvoError, as_flags


class _Group(click.Group):
    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        """click's main, with its usage errors as one line (click prints usage, a hint and the error: 4 lines)."""
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _NO_ARGS as exc:  # plain `nfvo`: the help, as click shows it
            exc.show()
            rv = exc.exit_code
        except click.UsageError as exc:
            where = exc.ctx.command_path if exc.ctx is not None else "nfvo"
            click.echo(f"nfvo: error: {_one_line(exc.format_message())} (see {where} --help)", err=True)
            rv = exc.exit_code
        except click.ClickException as exc:
            click.echo(f"nfvo: error: {_one_line(exc.format_message())}", err=True)
            rv = exc.exit_code
        except click.Abort:
            click.echo("nfvo: interrupted", err=True)
            rv = 130
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except NfvoError as exc:
            click.echo(f"nfvo: error: {as_flags(str(exc))}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:  # click would print "Aborted!" and exit 1, the code of a failed CI gate
            click.echo("nfvo: interrupted", err=True)
            ctx.exit(130)


_NO_ARGS = getattr(click.exceptions, "NoArgsIsHelpError", ())


def _one_line(message: str) -> str:
    return " ".join(message.split())


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="nfvo")
def cli() -> None:
    """Monocular visual odometry from normal flow (DiffPoseNet), and trajectory evaluation that matches evo."""


def _register() -> None:
    import importlib
    import pkgutil

    for mod in sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")):
        module = importlib.import_module(f"{__name__}.{mod}")
        for command in getattr(module, "COMMANDS", ()):
            cli.add_command(command)


_register()


def main() -> None:
    try:
        cli(prog_name="nfvo")
    except KeyboardInterrupt:
        click.echo("nfvo: interrupted", err=True)
        sys.exit(130)
