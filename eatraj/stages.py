"""Resumable stage chains: each stage runs once per configuration and is skipped afterwards.

A stage writes into ``out/<name>/`` and, when it completes, records ``out/<name>/stage.json``
with its *key*: the hash of its own configuration chained with the keys of the stages before
it. On a later run a stage whose ``stage.json`` holds the same key is skipped (its recorded
summary is reused), so re-running an unchanged chain takes seconds and a changed setting reruns
that stage and every stage after it. ``from_stage`` forces a rerun from a named stage on.

A failure inside a stage is re-raised as :class:`StageError` naming the stage; the outputs of
the stages before it are untouched.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eatraj.config import config_hash
from eatraj.outputs import dumps_json

MARKER = "stage.json"


class StageError(ValueError):
    """A stage failed; the message starts with ``stage <name>:``."""


@dataclass(frozen=True)
class Stage:
    """One step of a chain.

    Attributes
    ----------
    name : directory name and the name users pass to ``--from``.
    config : the stage's own configuration (a config dataclass; hashed).
    run : ``run(stage_dir, results) -> summary``; ``results`` maps earlier stage names to
        their summaries. The summary must be JSON-ready.
    """

    name: str
    config: Any
    run: Callable[[Path, dict[str, dict[str, Any]]], dict[str, Any]]


def _chain_key(previous: str, config: Any) -> str:
    return hashlib.sha256(f"{previous}:{config_hash(config)}".encode()).hexdigest()


def _read_marker(stage_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((stage_dir / MARKER).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _write_marker(stage_dir: Path, record: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{MARKER}.", dir=stage_dir)
    with os.fdopen(fd, "w") as fh:
        fh.write(dumps_json(record))
    os.replace(tmp, stage_dir / MARKER)


def run_chain(
    stages: Sequence[Stage], out: Path, from_stage: str | None = None
) -> dict[str, dict[str, Any]]:
    """Run ``stages`` in order under ``out``; return per stage ``{key, seconds, skipped, summary}``.

    Raises
    ------
    ValueError
        If ``from_stage`` names no stage.
    StageError
        If a stage raises ``ValueError``, ``RuntimeError`` or ``OSError``.
    """
    names = [s.name for s in stages]
    if from_stage is not None and from_stage not in names:
        raise ValueError(f"--from: unknown stage '{from_stage}' (stages: {', '.join(names)})")
    forced = names.index(from_stage) if from_stage is not None else len(names)
    records: dict[str, dict[str, Any]] = {}
    summaries: dict[str, dict[str, Any]] = {}
    key = ""
    for i, stage in enumerate(stages):
        key = _chain_key(key, stage.config)
        stage_dir = Path(out) / stage.name
        marker = _read_marker(stage_dir)
        if i < forced and marker is not None and marker.get("key") == key:
            records[stage.name] = {**marker, "skipped": True}
            summaries[stage.name] = marker["summary"]
            continue
        (stage_dir / MARKER).unlink(missing_ok=True)
        stage_dir.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        try:
            summary = json.loads(dumps_json(stage.run(stage_dir, summaries)))
        except (ValueError, RuntimeError, OSError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise StageError(f"stage {stage.name}: {first}") from exc
        record = {"key": key, "seconds": time.perf_counter() - start, "summary": summary}
        _write_marker(stage_dir, record)
        records[stage.name] = {**record, "skipped": False}
        summaries[stage.name] = summary
    return records
