"""Pipeline stage ``report``: ``report/report.md`` and ``report/report.html`` with the figures.

The content (headline numbers, verdict, tables, figures) is :mod:`report.pipeline`; this stage
only hands it the run directory, the earlier stages' summaries and wall seconds (their
:data:`eatraj.stages.MARKER` records) and the ``[report]`` options.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from eatraj.pipeline.context import Context
from eatraj.stages import MARKER, Stage
from render.outputs import RunWriter
from report.pipeline import write_report


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    seconds = [
        (name, json.loads((ctx.out / name / MARKER).read_text())["seconds"]) for name in results
    ]
    with RunWriter(stage_dir) as run:
        return write_report(ctx.out, run, results, ctx.scenario, ctx.cfg.report.dpi, seconds)


def stage(ctx: Context) -> Stage:
    """The report stage of ``ctx`` (see the module docstring)."""
    return Stage("report", ctx.cfg.report, lambda d, r: _run(ctx, d, r))
