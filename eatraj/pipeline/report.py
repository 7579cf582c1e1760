"""Pipeline stage ``report``: ``report/report.md`` and ``report/report.html`` with the figures.

The content (headline numbers, verdict, tables, figures) is :mod:`report.pipeline`; this stage
only hands it the run directory, the earlier stages' summaries and wall seconds (their
:data:`eatraj.stages.MARKER` records, checksums verified: :func:`eatraj.stages.read_marker`)
and the ``[report]`` options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eatraj.pipeline.context import Context
from eatraj.stages import Stage, read_marker
from render.outputs import RunWriter
from report.pipeline import write_report


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    seconds = [(name, read_marker(ctx.out / name)["seconds"]) for name in results]
    with RunWriter(stage_dir) as run:
        return write_report(ctx.out, run, results, ctx.scenario, ctx.cfg.report.dpi, seconds)


def stage(ctx: Context) -> Stage:
    """The report stage of ``ctx`` (see the module docstring)."""
    return Stage("report", ctx.cfg.report, lambda d, r: _run(ctx, d, r))
