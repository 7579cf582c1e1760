"""How the commands are declared and how they run their jobs: one way for every command.

- Declaration: :func:`add_command` (a command with ``--config``, ``--out`` and the job options
  where it has them), :func:`add_group` (a command of sub-commands), :func:`add_schema_flags`
  (flags typed from the config schema's fields, with the defaults in the help if asked).
- The options that choose where a job runs (``--workers``, ``--engine``, ``--scheduler``): they
  never change the data, so they are kept out of the configuration that a job records and hashes
  (:data:`render.options.RUN_OPTIONS`, :func:`render.options.job_config`).
- Running: :func:`resolve_job` (the schema from ``--config`` with the flags over it); the job of
  a config's grid is :func:`render.job.grid_spec`, the measurement job of a config's sensor on
  the engine it names :func:`perception.measure.measure_job`.

``--tls-ca-file``, ``--tls-cert`` and ``--tls-key`` (PEM files) secure the connection to a
remote Dask scheduler (``--scheduler tls://HOST:PORT``): :func:`dask_tls` applies them as
Dask's TLS configuration for the command (:func:`render.engines.tls_config`), so the client is
built with ``distributed.security.Security`` and refuses unencrypted schedulers. They are not
config keys (certificates are credentials, not part of a job).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from eatraj.config import resolve

TLS_OPTIONS = {"tls_ca_file": "--tls-ca-file", "tls_cert": "--tls-cert", "tls_key": "--tls-key"}
"""argparse destinations of the TLS options and their flags."""


def add_job_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--workers``, ``--engine`` and ``--scheduler`` (defaults ``None``: not given)."""
    parser.add_argument("--workers", type=int, default=None, help="worker processes (0: inline)")
    parser.add_argument("--engine", choices=["local", "dask"], default=None)
    parser.add_argument(
        "--scheduler", default=None, help="Dask scheduler address (tcp://... or tls://...)"
    )
    parser.add_argument("--tls-ca-file", type=Path, default=None, help="Dask TLS: CA file (PEM)")
    parser.add_argument(
        "--tls-cert", type=Path, default=None, help="Dask TLS: client certificate (PEM)"
    )
    parser.add_argument("--tls-key", type=Path, default=None, help="Dask TLS: client key (PEM)")


@contextlib.contextmanager
def dask_tls(args: argparse.Namespace) -> Iterator[None]:
    """Apply the command's TLS options (if any) as Dask's configuration for the block.

    Raises
    ------
    ValueError
        Only some of the three options are given, or one is not a readable file.
    """
    given = {dest: getattr(args, dest, None) for dest in TLS_OPTIONS}
    if not any(v is not None for v in given.values()):
        yield
        return
    missing = [TLS_OPTIONS[d] for d, v in given.items() if v is None]
    if missing:
        raise ValueError(
            f"TLS needs --tls-ca-file, --tls-cert and --tls-key ({missing[0]} missing)"
        )
    for dest, path in given.items():
        if not Path(path).is_file():
            raise ValueError(f"{TLS_OPTIONS[dest]}: {path} is not a file")
    import dask

    from render.engines import tls_config

    with dask.config.set(tls_config(given["tls_ca_file"], given["tls_cert"], given["tls_key"])):
        yield


def add_command(
    subparsers: argparse._SubParsersAction,
    name: str,
    func: Callable[[argparse.Namespace], int],
    summary: str,
    description: str,
    *,
    config: str | None = None,
    out: str | None = None,
    job: bool = False,
) -> argparse.ArgumentParser:
    """Add the command ``name`` running ``func``, with ``--config`` (its help ``config``),
    ``--out`` (required, help ``out``) and the job options (``job``) where given."""
    parser = subparsers.add_parser(name, help=summary, description=description)
    if config is not None:
        parser.add_argument("--config", type=Path, default=None, help=config)
    if out is not None:
        parser.add_argument("--out", type=Path, required=True, help=out)
    if job:
        add_job_arguments(parser)
    parser.set_defaults(func=func)
    return parser


def add_group(
    subparsers: argparse._SubParsersAction, name: str, summary: str, description: str, metavar: str
) -> argparse._SubParsersAction:
    """Add the command group ``name``; returns its sub-command parsers (one is required)."""
    parser = subparsers.add_parser(name, help=summary, description=description)
    return parser.add_subparsers(dest="subcommand", metavar=metavar, required=True)


def flag_overrides(args: argparse.Namespace, schema: type) -> dict[str, Any]:
    """The command-line values of ``schema``'s fields: every flag whose destination is a field
    (``None``: not given)."""
    return {
        f.name: getattr(args, f.name) for f in dataclasses.fields(schema) if hasattr(args, f.name)
    }


def resolve_job(schema: type, args: argparse.Namespace, **flags: Any) -> Any:
    """``schema`` resolved from ``args.config`` with the command line over it: the flags of its
    fields (:func:`flag_overrides`) and ``flags`` (those named otherwise, e.g. ``--seed`` for
    ``root_seeds``)."""
    return resolve(schema, args.config, flag_overrides(args, schema) | flags)


def default_text(value: Any) -> str:
    """A default as ``--help`` states it: ``on``/``off``, a list space-separated, ``none``."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list):
        return " ".join(str(v) for v in value) if value else "none"
    return "none" if value is None else str(value)


def _flag_kind(hint: Any) -> dict[str, Any]:
    """argparse keywords of an option type: ``Literal`` -> choices, ``bool`` -> ``--x`` /
    ``--no-x``, ``list[T]`` -> one or more ``T``, ``T | None`` -> ``T``, else ``type``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return {"choices": list(args)}
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is list:
        return {"nargs": "+", "type": args[0]}
    if origin in (typing.Union, types.UnionType):
        return _flag_kind(next(a for a in args if a is not type(None)))
    return {"type": hint}


def add_schema_flags(
    parser: argparse.ArgumentParser,
    schema: type,
    flags: Sequence[tuple[str, dict[str, Any], str]],
    *,
    show_defaults: bool = False,
    names: Mapping[str, str] | None = None,
) -> None:
    """Add a flag for each ``(field, argparse keywords, help)`` of ``flags``: ``--<field>``
    (dashes for underscores, or ``names[field]``), typed as the ``schema``'s field
    (:func:`_flag_kind`; the keywords add to it, e.g. ``metavar``), default ``None`` (not
    given); with ``show_defaults`` the help ends with the field's default."""
    hints, defaults = typing.get_type_hints(schema), schema()
    for name, kwargs, text in flags:
        if show_defaults:
            text = f"{text} (default: {default_text(getattr(defaults, name))})"
        flag = (names or {}).get(name, "--" + name.replace("_", "-"))
        kind = _flag_kind(hints[name]) | kwargs
        parser.add_argument(flag, dest=name, default=None, help=text, **kind)
