"""The ``cao-sweep`` command line (typer).  Only this package prints.

Each command lives in its own module that defines ``register(app)``; the list below is
the one place commands are wired in.  Every user error (bad configuration, bad spec,
missing file) becomes one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import importlib
import sys
import warnings

import typer

from caosweep import __version__
from caosweep.cli import output
from caosweep.config import ConfigError, ConfigWarning
from caosweep.store.lock import LockHeld
from caosweep.sweep.spec import SpecError

app = typer.Typer(
    name="cao-sweep",
    help="Parameter sweeps of a two-stage cascade AO system (SH 1 kHz + pyramid 4 kHz).\n\n"
         "Example: cao-sweep run sweeps/default.toml --jobs 2 && cao-sweep status "
         "results/default.h5\n\n"
         "Shell completion: cao-sweep --install-completion.  Plain output (no colours, no "
         "redrawn progress) when NO_COLOR is set or stderr is not a terminal.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
    # plain help screens (no boxes, no styles) when NO_COLOR is set or TERM=dumb
    rich_markup_mode=None if output.plain_env() else "rich",
)

#: Command modules, in the order they appear in --help.
_COMMAND_MODULES = (
    "caosweep.cli.run",
    "caosweep.cli.status",
    "caosweep.cli.export",
    "caosweep.cli.simulate",
    "caosweep.cli.system",
    "caosweep.cli.photometry",
    "caosweep.cli.analyze",
    "caosweep.cli.report",
    "caosweep.cli.optical_gains",
    "caosweep.cli.speckle",
    "caosweep.cli.budget",
)


def _version(value: bool):
    if value:
        typer.echo(f"cao-sweep {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                        help="Print the version and exit."),
          quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or notes on "
                                     "stderr (results and errors are still printed)."),
          verbose: bool = typer.Option(False, "--verbose", "-v", help="More detail on stderr "
                                       "(one line per finished job, with its key).")):
    """cao-sweep: simulate and sweep a two-stage cascade adaptive-optics system."""
    if quiet and verbose:
        raise UserError("--quiet and --verbose: give one or the other")
    output.set_verbosity(output.QUIET if quiet else output.VERBOSE if verbose
                         else output.NORMAL)


for _mod in _COMMAND_MODULES:
    importlib.import_module(_mod).register(app)


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """Configuration warnings (:class:`ConfigWarning`) as one line on stderr; others as
    Python prints them."""
    if issubclass(category, ConfigWarning):
        typer.echo(f"cao-sweep: warning: {message}", err=True)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line),
              file=file or sys.stderr, end="")


class UserError(Exception):
    """An error caused by the user's input: reported as one line, exit code 2."""


def main() -> None:
    """Console entry point: run the app, turning user errors into one-line messages."""
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            code = app(standalone_mode=False)     # a command's typer.Exit(n) comes back as n
    except (ConfigError, SpecError, UserError, LockHeld) as exc:
        typer.echo(f"cao-sweep: error: {exc}", err=True)
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        typer.echo("cao-sweep: aborted", err=True)
        sys.exit(130)
    except Exception as exc:  # usage errors of typer's click layer: shown as one line
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):
            exc.show()
            sys.exit(exc.exit_code)
        raise
    if isinstance(code, int) and code:
        sys.exit(code)
