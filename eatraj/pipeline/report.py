"""Pipeline stage ``report``: ``report/report.md`` and ``report/report.html`` with the figures.

The content (headline numbers, verdict, tables, figures) is :mod:`eatraj.pipeline_report`; this
stage only hands it the run directory, the earlier stages' summaries and the ``[report]``
options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eatraj import pipeline_report
from eatraj.pipeline.context import Context
from eatraj.stages import Stage


def _run(ctx: Context, stage_dir: Path, results: dict[str, Any]) -> dict[str, Any]:
    return pipeline_report.write_report(
        ctx.out, stage_dir, results, ctx.scenario, ctx.cfg.report.dpi
    )


def stage(ctx: Context) -> Stage:
    """The report stage of ``ctx`` (see the module docstring)."""
    return Stage("report", ctx.cfg.report, lambda d, r: _run(ctx, d, r))
