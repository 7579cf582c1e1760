"""Run directories: all-or-nothing writing of a command's results (next to the dataset
directories of :mod:`render.manifest`).

A command opens a :class:`RunWriter` on its ``--out`` directory and writes every result file
through it. Files go to a hidden staging directory inside ``--out``, ``.staging-<pid>-<random>``;
when the ``with`` block ends without an exception they are moved into place (one ``os.replace``
each, atomic per file), and when it raises, the staging directory is removed, so a failed
command leaves no partial results and does not touch files a previous run wrote there. A staging
directory left by a killed process (SIGKILL) is removed by the next writer in that directory:
only real directories with that name pattern whose process is gone.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from render.manifest import remove_dead_writes


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def _finite_or_none(value: Any) -> Any:
    """Replace non-finite floats by None so that the JSON stays standard."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def dumps_json(data: Any) -> str:
    """Indented, standard JSON (NaN/inf become null; numpy values become plain numbers)."""
    plain = json.loads(json.dumps(data, default=_json_default))
    return json.dumps(_finite_or_none(plain), indent=2, allow_nan=False) + "\n"


def _writable_anchor(path: Path) -> Path:
    """``path`` if it exists, else its nearest existing parent (where it would be created)."""
    anchor = path.absolute()
    while not anchor.exists() and anchor != anchor.parent:
        anchor = anchor.parent
    return anchor


def check_out_dir(
    out: Path, option: str = "--out", inputs: Mapping[str, Path] | None = None
) -> None:
    """Refuse an output directory before any computation: one that is a file, cannot be
    written, or is (or lies inside) one of the ``inputs`` directories (option name -> path).

    Raises
    ------
    ValueError
        Naming ``option`` and the problem.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out} exists and is not a directory")
    anchor = _writable_anchor(out)
    if not anchor.is_dir() or not os.access(anchor, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {out}: cannot write to {anchor}")
    resolved = out.resolve()
    for name, path in (inputs or {}).items():
        source = Path(path).resolve()
        if resolved == source or source in resolved.parents:
            raise ValueError(
                f"{option} {out} is the {name} directory or inside it; choose another directory"
            )


STAGING_PREFIX = ".staging-"
_STAGING = re.compile(r"^\.staging-(?P<pid>\d+)-[A-Za-z0-9_]+$")


def remove_dead_staging(out: Path) -> list[Path]:
    """Remove the staging directories in ``out`` left by writers whose process is gone.

    Only real directories (not links) named ``.staging-<pid>-<random>`` count; returns them.
    """
    return remove_dead_writes(out, STAGING_PREFIX, _STAGING, folders=True)


class RunWriter:
    """Stage result files and move them into ``out`` only when the whole command succeeds.

    Parameters
    ----------
    out
        The run directory (created if needed; must be writable).

    Examples
    --------
    >>> with RunWriter(Path("data/runs/x")) as run:            # doctest: +SKIP
    ...     run.write_json("summary.json", {"ok": True})
    ...     fig.savefig(run.path("errors.png"))
    """

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self._staging: Path | None = None

    def __enter__(self) -> RunWriter:
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            remove_dead_staging(self.out)
            prefix = f"{STAGING_PREFIX}{os.getpid()}-"
            self._staging = Path(tempfile.mkdtemp(prefix=prefix, dir=self.out))
        except OSError as exc:
            raise OSError(f"cannot write to output directory {self.out}: {exc.strerror}") from exc
        return self

    def path(self, name: str) -> Path:
        """Staging path for the result file ``name`` (relative to the run directory)."""
        if self._staging is None:
            raise RuntimeError("RunWriter used outside its with-block")
        target = self._staging / name
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def write_json(self, name: str, data: Any) -> Path:
        """Write ``data`` as JSON to the result file ``name``."""
        target = self.path(name)
        target.write_text(dumps_json(data))
        return target

    def write_text(self, name: str, text: str) -> Path:
        """Write ``text`` to the result file ``name``."""
        target = self.path(name)
        target.write_text(text)
        return target

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        staging, self._staging = self._staging, None
        if staging is None:
            return
        try:
            if exc_type is None:
                for src in sorted(p for p in staging.rglob("*") if p.is_file()):
                    dst = self.out / src.relative_to(staging)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(src, dst)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
