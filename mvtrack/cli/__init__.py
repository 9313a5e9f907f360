"""The ``mvtrack`` command line (thin: parse, load, call one function, write).

Each command lives in its own module of this package and registers itself on
:data:`main` through :func:`command`. Errors derived from
:class:`~mvtrack.errors.MvtrackError` become one line on stderr and the exit
code of their class; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

from . import _startup  # noqa: F401  (first: settings that must precede numpy's import)

import functools
import importlib
import logging
import os
import signal
import sys
import threading

import click

from .. import __version__
from ..errors import MvtrackError

log = logging.getLogger("mvtrack")

#: Command modules, in ``--help`` order.
COMMAND_MODULES = ("simulate", "calibrate", "fit_init", "track", "evaluate", "export",
                   "overlay", "plot")


class _State:
    debug = False


def _setup_logging(verbosity: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbosity > 0 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("mvtrack: %(message)s"))
    root = logging.getLogger("mvtrack")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="mvtrack")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.option("-v", "--verbose", count=True, help="More log output on stderr.")
@click.option("-q", "--quiet", is_flag=True, help="Only warnings and errors on stderr (no progress bars).")
@click.pass_context
def main(ctx: click.Context, debug: bool, verbose: int, quiet: bool) -> None:
    """Markerless motion capture of a human body from several synchronized cameras.

    Fit a 12-part articulated model once (fit-init), then track it frame by
    frame by solving one least-squares system of the brightness-constancy
    equations of all cameras (track). Machine-readable results go to stdout
    or -o; progress and logs go to stderr.
    """
    _State.debug = debug
    ctx.obj = {"quiet": quiet, "debug": debug}
    _setup_logging(verbose, quiet)


def progress_enabled() -> bool:
    """Progress bars on stderr unless --quiet (or stderr is not a terminal and MVTRACK_PROGRESS=0)."""
    ctx = click.get_current_context(silent=True)
    root = ctx.find_root() if ctx else None
    if root and root.obj and root.obj.get("quiet"):
        return False
    return not (os.environ.get("MVTRACK_PROGRESS", "").strip() == "0" and not sys.stderr.isatty())


class _Interrupt:
    """Ctrl-C (SIGINT) as a flag as well as a KeyboardInterrupt: Python drops the exception when the
    signal lands in a finaliser or a C callback, the flag stays for :func:`check_interrupt`."""

    flag = threading.Event()

    @classmethod
    def handler(cls, signum, frame):
        cls.flag.set()
        raise KeyboardInterrupt

    @classmethod
    def install(cls):
        """The handler, where Python's default one is installed (main thread); returns the old one."""
        cls.flag.clear()
        if threading.current_thread() is not threading.main_thread() or \
                signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
            return None
        return signal.signal(signal.SIGINT, cls.handler)


def check_interrupt() -> None:
    """Raise KeyboardInterrupt if Ctrl-C came since the command started (long loops call it)."""
    if _Interrupt.flag.is_set():
        raise KeyboardInterrupt


def guard(name: str):
    """The standard error handling of a command (also for subcommands of a group):
    MvtrackError -> one line ``mvtrack NAME: error: ...`` and its exit code."""

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            old = _Interrupt.install()
            try:
                return fn(*args, **kwargs)
            except MvtrackError as exc:
                if _State.debug:
                    raise
                msg = str(exc).replace("\n", " ")
                click.echo(f"mvtrack {name}: error: {msg}", err=True)
                sys.exit(exc.exit_code)
            except KeyboardInterrupt:
                click.echo(f"mvtrack {name}: interrupted", err=True)
                sys.exit(130)
            except BrokenPipeError:
                # downstream closed the pipe (e.g. `| head`): not an error
                try:
                    sys.stdout = None  # type: ignore[assignment]
                except Exception:
                    pass
                sys.exit(0)
            finally:
                if old is not None:
                    signal.signal(signal.SIGINT, old)

        return wrapper

    return deco


def command(name: str, **kw):
    """Register a command on :data:`main` with the standard error handling."""

    def deco(fn):
        return main.command(name, **kw)(guard(name)(fn))

    return deco


for _mod in COMMAND_MODULES:
    importlib.import_module(f"{__name__}.{_mod}")
