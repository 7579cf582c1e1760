"""``eatraj pipeline``: measure -> envelope -> plan -> evaluate -> report, resumable.

Runs the whole chain of :mod:`eatraj.pipeline` into ``--out`` with the embedded default (or a
TOML file, docs/pipeline.md): a measurement job over a state grid with the shipped keypoint
model, the envelope fit, rendezvous plans for ``lambda_obs = 0, 1, 2, 3``, their closed-loop
evaluation with the envelope's output sets and with perception in the loop, and
``report/report.md`` / ``report/report.html``. ``summary.json`` holds the per-stage wall times,
which stages were skipped, the headline numbers, the resolved config and the version. A stage
whose output exists with the same configuration is skipped; ``--from STAGE`` reruns from it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from eatraj import pipeline
from eatraj.job_options import add_job_arguments, resolve_job


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``pipeline`` command."""
    parser = subparsers.add_parser(
        "pipeline",
        help="end to end: measure, fit the envelope, plan, fly the plans with perception in "
        "the loop, report",
        description="Run (or resume) the end-to-end pipeline into --out: a perception "
        "measurement job over a state grid, the envelope fit, rendezvous plans for each "
        "lambda_obs, their closed-loop evaluation (envelope output sets and rendered "
        "perception in the loop), and report.md / report.html. Unchanged stages are skipped.",
    )
    parser.add_argument("--config", type=Path, default=None, help="TOML file (docs/pipeline.md)")
    parser.add_argument(
        "--from",
        dest="from_stage",
        choices=pipeline.STAGES,
        default=None,
        help="rerun from this stage on (earlier stages are reused when unchanged)",
    )
    add_job_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Resolve the config, run the chain, print where the report is."""
    from eatraj.pipeline.chain import run_pipeline
    from eatraj.pipeline_config import PipelineConfig

    cfg = resolve_job(PipelineConfig, args)
    summary = run_pipeline(cfg, args.out, args.from_stage)
    for name, stage in summary["stages"].items():
        state = "skipped" if stage["skipped"] else f"{stage['seconds']:.1f} s"
        print(f"{name:<9} {state}")
    print(f"report: {Path(args.out) / summary['report']['markdown']}")
    return 0
