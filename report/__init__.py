"""Presentation: figures and reports of the planning commands and the pipeline (matplotlib, Agg).

:mod:`report.document` renders a list of blocks as ``report.md`` and a self-contained
``report.html``; :mod:`report.figures` holds the figures shared by the planning commands and the
pipeline; :mod:`report.pipeline` (with :mod:`report.closed_loop`) is the pipeline's report;
:mod:`report.verdicts` words its significance levels; :mod:`report.format` writes its numbers
(``n/a`` where there is none). The package imports ``planner`` and ``envelope`` (never ``eatraj``,
never torch); it writes through a run directory the caller opens (an object with ``path(name)`` and
``write_text(name, text)``).
"""
