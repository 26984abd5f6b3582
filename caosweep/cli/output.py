"""Console output helpers shared by the commands: verbosity and plain mode.

The root options ``cao-sweep --quiet`` and ``cao-sweep --verbose`` set the verbosity for the
whole invocation (:func:`set_verbosity`); commands write their messages on stderr through
:func:`info` (hidden by ``--quiet``; commands add extra lines when :func:`is_verbose`), and
write their results on stdout as before (never hidden).  Errors are never hidden.

**Plain mode.**  Redrawn progress bars, cursor movement and colours are used only on an
interactive terminal; :func:`plain` is true, and output is one plain line per event, when
the stream is not a terminal (logs, pipes, CI), when the ``NO_COLOR`` environment variable
is set to a non-empty value (https://no-color.org), or when ``TERM`` is ``dumb``.  The help
screens are then plain text too (click's formatting instead of rich's boxes and styles;
decided when ``caosweep.cli`` is imported, see :func:`plain_env`).
"""

from __future__ import annotations

import os
import sys
from typing import TextIO

import typer

#: Verbosity levels.
QUIET, NORMAL, VERBOSE = 0, 1, 2

_state = {"level": NORMAL}


def set_verbosity(level: int) -> None:
    """Set the verbosity of this process.

    Parameters
    ----------
    level : int
        :data:`QUIET`, :data:`NORMAL` or :data:`VERBOSE`.

    Raises
    ------
    ValueError
        If ``level`` is not one of the three levels.
    """
    if level not in (QUIET, NORMAL, VERBOSE):
        raise ValueError(f"verbosity must be {QUIET}, {NORMAL} or {VERBOSE}, got {level!r}")
    _state["level"] = level


def verbosity() -> int:
    """The current verbosity level (:data:`NORMAL` unless set)."""
    return _state["level"]


def is_quiet() -> bool:
    """True under ``--quiet``: no progress, no notes."""
    return _state["level"] == QUIET


def is_verbose() -> bool:
    """True under ``--verbose``: extra detail lines."""
    return _state["level"] == VERBOSE


def no_color() -> bool:
    """True when the ``NO_COLOR`` environment variable is set to a non-empty value."""
    return bool(os.environ.get("NO_COLOR", ""))


def plain_env() -> bool:
    """True when the environment asks for plain output everywhere: ``NO_COLOR`` set
    (non-empty) or ``TERM=dumb``.  The help screens are then plain text, without rich's
    boxes and styles."""
    return no_color() or os.environ.get("TERM") == "dumb"


def plain(stream: TextIO | None = None) -> bool:
    """True when output to ``stream`` must be plain lines (no colours, no redrawing).

    Parameters
    ----------
    stream : file-like, optional
        The stream written to (default ``sys.stderr``, where progress goes).

    Returns
    -------
    bool
        True if ``NO_COLOR`` is set (non-empty), ``TERM`` is ``dumb``, or ``stream`` is
        not an interactive terminal.
    """
    stream = sys.stderr if stream is None else stream
    if plain_env():
        return True
    isatty = getattr(stream, "isatty", None)
    return not (callable(isatty) and isatty())


def info(message: str) -> None:
    """A note or progress line on stderr, unless ``--quiet``."""
    if _state["level"] >= NORMAL:
        typer.echo(message, err=True)
