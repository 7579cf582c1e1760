"""TOML configuration: typed, validated, overridable from the command line.

Each command describes its options as a frozen dataclass (the *schema*). A run's configuration
is resolved in three layers, later ones winning:

1. the dataclass defaults (the embedded default),
2. the TOML file given with ``--config`` (unknown keys and wrong types are errors naming the key),
3. the command-line options that were given explicitly (``None`` means "not given").

The resolved configuration is saved in the run directory (``summary.json``) and hashed, so a
stage can tell whether an existing output was made with the same settings.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the key."""


def _check_value(key: str, value: Any, hint: Any) -> Any:
    """Validate and normalise ``value`` against the type ``hint``; return the clean value."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        return _check_union(key, value, args)
    if origin is typing.Literal:
        if value not in args:
            allowed = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{key}: {value!r} is not one of {allowed}")
        return value
    if origin in (list, tuple):
        return _check_sequence(key, value, origin, args)
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return build(hint, value, prefix=f"{key}.")
    return _check_scalar(key, value, hint)


def _check_union(key: str, value: Any, args: tuple) -> Any:
    """``value`` as the first member type of the union ``args`` that accepts it."""
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _check_value(key, value, arg)
        except ConfigError as exc:
            errors.append(str(exc))
    raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")


def _check_sequence(key: str, value: Any, origin: type, args: tuple) -> Any:
    """``value`` as a list (or tuple: fixed length unless ``tuple[T, ...]``) of ``args``."""
    if not isinstance(value, list | tuple):
        raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _check_value(f"{key}[{i}]", v, a)
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    item = args[0] if args else Any
    clean = [_check_value(f"{key}[{i}]", v, item) for i, v in enumerate(value)]
    return tuple(clean) if origin is tuple else clean


def _check_scalar(key: str, value: Any, hint: Any) -> Any:
    """``value`` as a ``bool``, ``int``, ``float`` (finite), ``str`` or ``Path``."""
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str | Path):
            raise ConfigError(f"{key}: expected a path string, got {value!r}")
        return Path(value)
    raise ConfigError(f"{key}: unsupported option type {hint!r}")


def build(schema: type[T], values: Mapping[str, Any], prefix: str = "", base: Any = None) -> T:
    """Build a ``schema`` instance from a mapping, validating every key and value.

    Parameters
    ----------
    schema
        A dataclass type whose field annotations are the option types.
    values
        Raw values (from TOML or the command line). Missing keys take the dataclass default,
        or ``base``'s value when given.
    prefix
        Key prefix used in error messages for nested tables.
    base
        A ``schema`` instance whose values the missing keys take. A nested table is merged
        over its field's default instance the same way: a field declared with another
        instance than its type's defaults (e.g. the pipeline's ``[plan.scvx]``, the
        rendezvous SCvx settings) keeps that instance's values for the keys a table leaves out;
        so does a field of type ``Settings | None`` whose default is an instance.

    Raises
    ------
    ConfigError
        On an unknown key, a wrong type, a non-finite number, or a value that the schema's
        ``__post_init__`` rejects.
    """
    hints = typing.get_type_hints(schema)
    fields = {f.name: f for f in dataclasses.fields(schema) if f.init}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}' (known keys: {known})")
    clean = {}
    for k, v in values.items():
        table = _table_type(hints[k])
        if table is not None and isinstance(v, Mapping):
            default = getattr(base, k) if base is not None else _field_default(fields[k])
            merged = default if isinstance(default, table) else None
            clean[k] = build(table, v, prefix=f"{prefix}{k}.", base=merged)
        else:
            clean[k] = _check_value(prefix + k, v, hints[k])
    if base is not None:
        clean = {k: getattr(base, k) for k in fields if k not in clean} | clean
    try:
        return schema(**clean)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix.rstrip('.') or schema.__name__}: {exc}") from exc


def _table_type(hint: Any) -> type | None:
    """The dataclass a TOML table of a field of type ``hint`` builds: ``hint`` itself, or the
    one dataclass member of a union such as ``Settings | None``; ``None`` otherwise."""
    if dataclasses.is_dataclass(hint):
        return hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(hint) if dataclasses.is_dataclass(a)]
        if len(members) == 1:
            return members[0]
    return None


def _field_default(field: dataclasses.Field) -> Any:
    """The field's default value (``None`` when it has none)."""
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


def read_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file; raise ``ConfigError`` with the file name when it is missing or bad."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"--config: {path} is a directory, not a file") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"config file {path} is not UTF-8 text (byte {exc.start} cannot be decoded); "
            "give a TOML file"
        ) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc.strerror}") from exc


def resolve(
    schema: type[T], path: Path | None = None, overrides: Mapping[str, Any] | None = None
) -> T:
    """Resolve a configuration: defaults, then the TOML file, then explicit overrides.

    ``overrides`` entries whose value is ``None`` are ignored (option not given).
    """
    values: dict[str, Any] = read_toml(Path(path)) if path is not None else {}
    for key, value in (overrides or {}).items():
        if value is not None:
            values[key] = value
    return build(schema, values)


def to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dictionary of a (possibly nested) config dataclass.

    A field with ``metadata={"omit_if_default": True}`` is left out while it has its default
    (``default``, or what ``default_factory`` makes): an option added later then leaves the
    hashes of existing configurations unchanged.
    """

    def at_default(f: dataclasses.Field, value: Any) -> bool:
        if f.default_factory is not dataclasses.MISSING:
            return value == f.default_factory()
        return value == f.default

    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {
                f.name: convert(getattr(value, f.name))
                for f in dataclasses.fields(value)
                if not (f.metadata.get("omit_if_default") and at_default(f, getattr(value, f.name)))
            }
        if isinstance(value, list | tuple):
            return [convert(v) for v in value]
        if isinstance(value, Path):
            return str(value)
        return value

    return convert(config)


def config_hash(config: Any) -> str:
    """Stable SHA-256 hex digest of a config (canonical JSON of ``to_dict``)."""
    text = json.dumps(to_dict(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def check_sweep(key: str, values: list[float]) -> None:
    """Raise ``ValueError`` unless ``values`` (a swept option, e.g. ``gamma``) is a non-empty
    list of finite, non-negative numbers."""
    if not values:
        raise ValueError(f"{key}: give at least one value")
    bad = [v for v in values if not (math.isfinite(v) and v >= 0)]
    if bad:
        raise ValueError(f"{key} must be finite and >= 0, got {bad[0]}")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"cannot write {value!r} to TOML")
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {type(value).__name__} to TOML")


def to_toml(values: dict[str, Any], prefix: str = "") -> str:
    """TOML text of a nested option table (``None`` values are left out: the default)."""
    lines = [
        f"{k} = {_toml_value(v)}" for k, v in values.items() if not isinstance(v, dict | type(None))
    ]
    for key, table in values.items():
        if isinstance(table, dict):
            name = f"{prefix}{key}"
            body = to_toml(table, f"{name}.")
            lines += ["", f"[{name}]", body] if body else []
    return "\n".join(lines).strip("\n")
