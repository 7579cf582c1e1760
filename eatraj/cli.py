"""The ``eatraj`` command line: discovers the subcommands in :mod:`eatraj.commands`.

Every error a user can cause is one line on stderr, ``eatraj <command>: error: <message>``,
and exit code 1:

- command-line errors (unknown option, missing ``--out``, a value of the wrong type): the
  parser's :meth:`Parser.error` (argparse's own usage block and exit code 2 are not used);
- a file option naming a directory or nothing (``--config``, ``--model``, ``--envelope``,
  ``--init``, ``envelope show FILE``), a directory option naming a file (``--data``,
  ``--out``): :func:`check_paths`, before the command runs;
- errors of the input found by the stages (bad config, bad file, infeasible problem, failed
  solver), raised as ``ValueError``, ``RuntimeError`` or ``OSError``.

Anything else is a bug: it is reported as one line ``eatraj <command>: internal error:
<type>: <message>`` (exit 1); ``-v`` also logs its traceback.
``eatraj --allow-large COMMAND ...`` lifts the size limits of :mod:`render.limits` and
:mod:`eatraj.limits` for the command (the same as ``EATRAJ_ALLOW_LARGE=1``).

Start-up: :func:`main` imports only the module of the command it runs (every module only for the
top-level help, no command or an unknown one), and each command imports its heavy dependencies
(cvxpy, torch, pandas, matplotlib) where it uses them (benchmarks/bench_startup.py).

BLAS threads: the command's own process runs numpy's and scipy's OpenBLAS on one thread
(``OPENBLAS_NUM_THREADS=1`` unless the environment sets it), as the job workers do
(:data:`render.engines.THREAD_ENV`). The problems here are small (6 x 6 to a few hundred columns);
with two threads each of the two OpenBLAS copies spins on a shared 2-core machine, which made a
9 x 9 ``scipy.linalg.expm`` 10-500x slower and the rendezvous plan ~1.7x the CPU time
(BENCHMARKS.md, "Dependency bisect (issue 22)").
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import pkgutil
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NoReturn

BLAS_THREADS_ENV = "OPENBLAS_NUM_THREADS"
"""Read by OpenBLAS when numpy or scipy first loads it: set before the imports below."""
os.environ.setdefault(BLAS_THREADS_ENV, "1")

from eatraj import commands, package_version  # noqa: E402
from render.limits import ALLOW_LARGE_ENV  # noqa: E402

FILE_OPTIONS = {
    "config": "--config",
    "model": "--model",
    "envelope": "--envelope",
    "init": "--init",
}
"""argparse destinations that name an input file, and their flags."""
DIRECTORY_OPTIONS = {"data": "--data", "out": "--out"}
"""argparse destinations that name a directory, and their flags."""

log = logging.getLogger("eatraj")


class UsageError(Exception):
    """A command-line error found by the parser; the message is the whole error line."""


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line and exit code 1 (see :func:`main`).

    Subparsers are built with the same class, so every subcommand behaves alike.
    """

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message.splitlines()[0] if message else ''}")


def command_modules(argv: Sequence[str] | None = None) -> list[str]:
    """The modules of :mod:`eatraj.commands` to register for ``argv``: the one that names the
    command, or all of them (``argv`` None, a top-level ``-h``/``--help``, no or an unknown
    command). Top-level options take no value, so the first other word is the command."""
    names = sorted(info.name for info in pkgutil.iter_modules(commands.__path__))
    for token in argv or ():
        if token in ("-h", "--help"):
            break
        if not token.startswith("-"):
            return [token] if token in names else names
    return names


def build_parser(argv: Sequence[str] | None = None) -> Parser:
    """The top-level parser with the parsers of :func:`command_modules` registered (every
    subcommand when ``argv`` is None)."""
    parser = Parser(
        prog="eatraj",
        description="Estimation-aware trajectory optimization with set-valued, state-dependent "
        "measurement uncertainty, and a perception-in-the-loop validation pipeline.",
    )
    parser.add_argument("--version", action="version", version=f"eatraj {package_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(
        "--allow-large",
        action="store_true",
        help=f"lift the size limits (rows, shards, camera, memory, roll-outs; {ALLOW_LARGE_ENV})",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in command_modules(argv):
        importlib.import_module(f"{commands.__name__}.{name}").register(sub)
    return parser


def check_paths(args: argparse.Namespace) -> None:
    """Refuse a directory given where a file is expected and a file where a directory is.

    Raises
    ------
    ValueError
        Naming the option and the path.
    """
    files = {**FILE_OPTIONS, "file": "FILE"} if args.command == "envelope" else FILE_OPTIONS
    for dest, flag in files.items():
        value = getattr(args, dest, None)
        if isinstance(value, Path) and value.is_dir():
            raise ValueError(f"{flag}: {value} is a directory, not a file")
        if isinstance(value, Path) and not value.exists():
            raise ValueError(f"{flag}: {value} not found")
    for dest, flag in DIRECTORY_OPTIONS.items():
        value = getattr(args, dest, None)
        if isinstance(value, Path) and value.exists() and not value.is_dir():
            raise ValueError(f"{flag}: {value} is a file, not a directory")


@contextlib.contextmanager
def _allow_large(enabled: bool) -> Iterator[None]:
    """Set ``EATRAJ_ALLOW_LARGE=1`` for the block when ``enabled`` (restored afterwards)."""
    if not enabled:
        yield
        return
    saved = os.environ.get(ALLOW_LARGE_ENV)
    os.environ[ALLOW_LARGE_ENV] = "1"
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(ALLOW_LARGE_ENV, None)
        else:
            os.environ[ALLOW_LARGE_ENV] = saved


def _first_line(exc: BaseException) -> str:
    """The message of ``exc`` as one line (an ``OSError`` as ``<file>: <reason>``)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``eatraj`` console script; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    name = " ".join(part for part in (args.command, getattr(args, "subcommand", None)) if part)
    try:
        check_paths(args)
        from eatraj.job_options import dask_tls  # the job commands' module: imported by them

        with _allow_large(args.allow_large), dask_tls(args):
            return int(args.func(args) or 0)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"eatraj {name}: error: {_first_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"eatraj {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line for the user, the traceback with -v
        log.debug("internal error", exc_info=True)
        print(
            f"eatraj {name}: internal error: {type(exc).__name__}: {_first_line(exc)}",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
