"""The ``eatraj`` command line: discovers the subcommands in :mod:`eatraj.commands`.

Errors caused by the input (bad config, bad file, infeasible problem, failed solver) surface as
``ValueError``, ``RuntimeError`` or ``OSError`` from the stages; they are printed as one line
on stderr, ``eatraj <command>: error: <message>``, and the exit code is 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

from eatraj import commands
from eatraj.outputs import package_version


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand module's parsers registered."""
    parser = argparse.ArgumentParser(
        prog="eatraj",
        description="Estimation-aware trajectory optimization with set-valued, state-dependent "
        "measurement uncertainty, and a perception-in-the-loop validation pipeline.",
    )
    parser.add_argument("--version", action="version", version=f"eatraj {package_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``eatraj`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    name = " ".join(part for part in (args.command, getattr(args, "subcommand", None)) if part)
    try:
        return int(args.func(args) or 0)
    except (ValueError, RuntimeError, OSError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"eatraj {name}: error: {message}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"eatraj {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
