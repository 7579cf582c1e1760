"""The end-to-end pipeline: measure -> envelope -> plan -> evaluate -> report.

Composition only: each stage calls the stage packages and passes files between them. One module
per stage, named as the stage, each exposing one function ``stage(ctx) -> Stage``
(:class:`eatraj.stages.Stage`: the name, the stage's key and its ``run(stage_dir, results)``);
:data:`STAGES` is the one list of stage names, in order (``--from`` choices, the report, the
tests). Adding a stage is one module ``eatraj/pipeline/<name>.py`` and one entry here
(docs/pipeline.md).

1. ``measure``: the measurement job of :mod:`perception.measure` (render, keypoint CNN, PnP) over
   the ``[measure]`` grid, on the render job machinery (:func:`render.job.run_job`; local
   processes or Dask). Dataset in ``measure/dataset-<hash>/``.
2. ``envelope``: :func:`envelope.fit_dataset.fit_dataset` on that dataset with the
   ``[envelope]`` options; ``envelope/envelope.json`` and its diagnostics (held-out coverage).
3. ``plan``: one SCvx rendezvous plan (:mod:`planner.rendezvous`) per ``lambda_obs`` with the
   learned envelope; ``plan/trajectories.parquet`` (:mod:`planner.trajectories`) and
   ``plan/plans.json``.
4. ``evaluate``: the observer along every plan driven (a) by measurements drawn from the
   envelope's output sets and (b) by the perception pipeline in the loop (the measurement job
   on the plans' nodes, one sample per roll-out; :mod:`planner.evaluation`).
5. ``report``: ``report/report.md`` and the self-contained ``report/report.html``
   (:mod:`report.pipeline`).

Stages are chained by :func:`eatraj.stages.run_chain` (:func:`eatraj.pipeline.chain.run_pipeline`
runs them): an unchanged stage is skipped, a changed one reruns with everything after it, and
``from_stage`` forces reruns. The two jobs write into directories named by the hash of what they
compute, so an interrupted job resumes its shards and a changed one starts fresh. ``workers``,
``engine`` and ``scheduler`` are not part of any key.
"""

STAGES: list[str] = ["measure", "envelope", "plan", "evaluate", "report"]
"""The stages in order; each names its module ``eatraj.pipeline.<name>`` and its directory."""
