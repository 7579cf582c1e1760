"""The report's words for the levels of :func:`planner.evaluation.lower_level`.

A comparison of two roll-out means (:func:`planner.evaluation.compare_metric`: ``difference``,
the baseline's mean minus the candidate's, and its ``standard_error``) is ``"significant"``
beyond ``Z_95`` standard errors, ``"one_se"`` beyond one and ``"not_lower"`` otherwise.
:data:`VERDICTS` is the one wording of these levels in every section of the pipeline's report;
its threshold is :data:`planner.evaluation.Z_95`.
"""

from __future__ import annotations

from planner.evaluation import Z_95

VERDICTS = {
    "significant": f"lower, significantly (more than {Z_95:.3g} standard errors)",
    "one_se": (
        f"lower by more than one standard error but NOT significantly (less than {Z_95:.3g})"
    ),
    "not_lower": "NOT lower by more than the standard error",
}
"""The wording of each :func:`planner.evaluation.lower_level` level."""
