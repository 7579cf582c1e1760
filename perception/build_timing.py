"""Wall-clock seconds of a resumable build, summed over every run that made it: ``RUN/timing.json``.

A build of the shipped curriculum takes hours and may be interrupted and resumed; the seconds of
one run then say nothing about the build. The ledger keeps, across runs of the same ``RUN``,

- ``stages``: seconds spent in each stage (``"phase 7 train"``, ``"eval"``), summed over runs,
  including the part of a stage that an interrupted run did (a resumed render continues by shard,
  a resumed training by epoch, so the part done is not redone);
- ``runs``: one entry per run, ``{"started", "seconds", "status"}`` with ``status`` one of
  ``"running"`` (written while it runs, and left by a run that was killed outright),
  ``"interrupted"`` (an exception or Ctrl-C ended it) or ``"finished"``.

The ledger is written atomically after every stage and when a run ends. It is ``complete`` when
every earlier run ended by itself (``"interrupted"`` or ``"finished"``): a run killed outright
(``kill -9``, power loss) loses the seconds of the stage it was in, so its total is then a lower
bound. The file carries the SHA-256 of its body; one that is damaged, malformed or a symbolic
link is not read: the build warns, starts a new ledger and marks it incomplete.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from render.manifest import write_json

NAME = "timing.json"
FORMAT = "eatraj-build-timing/1"
STATUSES = ("running", "interrupted", "finished")


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _checked_body(data: Any) -> dict[str, Any]:
    """The ledger body of the parsed file ``data``; ``ValueError`` naming what is wrong."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError("not a build timing file")
    body = data.get("body")
    if not isinstance(body, dict) or data.get("sha256") != _digest(body):
        raise ValueError("checksum mismatch")
    stages, runs = body.get("stages"), body.get("runs")
    if not isinstance(stages, dict) or not all(
        isinstance(k, str) and type(v) is float and v >= 0 for k, v in stages.items()
    ):
        raise ValueError("'stages' must map stage names to non-negative seconds")
    if not isinstance(runs, list) or not all(
        isinstance(r, dict)
        and type(r.get("seconds")) is float
        and r["seconds"] >= 0
        and r.get("status") in STATUSES
        and isinstance(r.get("started"), str)
        for r in runs
    ):
        raise ValueError("'runs' must be a list of {started, seconds, status}")
    return body


@dataclass
class BuildTiming:
    """The ledger of ``RUN/timing.json`` (module docstring).

    Attributes
    ----------
    stages
        Seconds per stage label, summed over runs.
    runs
        One ``{"started", "seconds", "status"}`` per run, oldest first.
    reset
        An earlier ledger existed but could not be read (so the totals miss its seconds).
    """

    stages: dict[str, float] = field(default_factory=dict)
    runs: list[dict[str, Any]] = field(default_factory=list)
    reset: bool = False
    _start: float = 0.0

    @classmethod
    def load(cls, out: Path) -> BuildTiming:
        """The ledger in ``out`` (a new one when there is none; see the module docstring for one
        that cannot be read)."""
        path = Path(out) / NAME
        if not path.exists() and not path.is_symlink():
            return cls()
        try:
            if path.is_symlink() or not path.is_file():
                raise ValueError("not a regular file")
            body = _checked_body(json.loads(path.read_bytes()))
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            print(
                f"warning: {path} is unreadable ({exc}); timing starts again and is marked "
                "incomplete",
                file=sys.stderr,
            )
            return cls(reset=True)
        return cls(dict(body["stages"]), list(body["runs"]), bool(body.get("reset", False)))

    def begin_run(self) -> None:
        """Start this run's entry (status ``"running"``)."""
        self._start = time.perf_counter()
        started = datetime.now(UTC).isoformat(timespec="seconds")
        self.runs.append({"started": started, "seconds": 0.0, "status": "running"})

    def add(self, label: str, seconds: float) -> None:
        """Add ``seconds`` spent in stage ``label`` in this run."""
        self.stages[label] = self.stages.get(label, 0.0) + float(seconds)
        self.runs[-1]["seconds"] = time.perf_counter() - self._start

    def end_run(self, status: str) -> None:
        """Close this run's entry with ``status`` (``"interrupted"`` or ``"finished"``)."""
        if status not in STATUSES[1:]:
            raise ValueError(f"status {status!r}: use 'interrupted' or 'finished'")
        self.runs[-1].update(seconds=time.perf_counter() - self._start, status=status)

    def save(self, out: Path) -> None:
        """Write the ledger to ``out/timing.json`` atomically, with the checksum of its body."""
        body = {"stages": self.stages, "runs": self.runs, "reset": self.reset}
        data = {"format": FORMAT, "body": body, "sha256": _digest(body)}
        write_json(Path(out) / NAME, data)

    @property
    def complete(self) -> bool:
        """Whether the totals hold every second of every run (module docstring); meant after
        :meth:`begin_run`: the last entry is this run, which is still running."""
        return not self.reset and all(r["status"] != "running" for r in self.runs[:-1])

    def summary(self) -> dict[str, Any]:
        """``{"runs", "seconds_all_runs", "stage_seconds_all_runs", "complete"}`` for a summary."""
        return {
            "runs": len(self.runs),
            "seconds_all_runs": sum(r["seconds"] for r in self.runs),
            "stage_seconds_all_runs": dict(self.stages),
            "complete": self.complete,
        }
