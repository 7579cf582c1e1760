"""The rendered sensor of the closed loop: the render job engines as the loop's sensor (b).

Closed loop (the pipeline's default, ``[evaluate] mode = "closed_loop"``): every plan is flown
by :mod:`planner.closed_loop` (truth with disturbances, Kalman filter with innovation gating,
tracking LQR on the estimate). :class:`RenderedMeasure` is its sensor (b): at node ``t`` the true
states of all roll-outs of all plans are rendered as one batch on a persistent pool of the job
engines (:class:`render.batch.BatchRunner`), the keypoint CNN and PnP give ``y``, and a rejected
estimate is a missing measurement. Roll-out ``r`` of plan ``k`` at node ``t`` has
``state_index = k (T+1) + t`` and ``sample_index = r``, with the render seed
``SeedSequence([seed, state_index, r])``, as in the replay's measurement job
(:mod:`planner.evaluation`, which also holds the statistics of both modes).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
import pandas as pd

log = logging.getLogger(__name__)
PROGRESS_S = 10.0

RENDERED_COLUMNS = ("y0", "y1", "y2", "ok", "z_norm", "range_m", "sun_angle_rad")
"""The measurement task's columns that the closed loop keeps."""


class RenderedMeasure:
    """Sensor (b) of the closed loop: render, CNN, PnP at the true states (module docstring).

    Parameters
    ----------
    runner : an open :class:`render.batch.BatchRunner` of the measurement task, with
        :data:`RENDERED_COLUMNS`.
    n_plans, rollouts, nodes : the layout ``K``, ``R``, ``T+1`` (flights stacked plan-major).
    seed : root seed of the render seeds.
    """

    def __init__(self, runner: Any, n_plans: int, rollouts: int, nodes: int, seed: int) -> None:
        self.runner = runner
        self.K, self.R, self.nodes, self.seed = n_plans, rollouts, nodes, seed
        self._frames: list[pd.DataFrame] = []
        self._start = self._last = time.perf_counter()

    def _progress(self, t: int) -> None:
        """A log line every ``PROGRESS_S`` seconds: node, renders, rate."""
        now = time.perf_counter()
        if now - self._last >= PROGRESS_S or t == self.nodes - 1:
            self._last = now
            n = (t + 1) * self.K * self.R
            log.info(
                "closed loop: node %d/%d, %d renders, %.1f renders/s",
                t + 1,
                self.nodes,
                n,
                n / max(now - self._start, 1e-9),
            )

    def __call__(self, t: int, X: np.ndarray) -> np.ndarray:
        """``Y: [K R, 3]`` at node ``t`` for the true states ``X: [K R, 6]`` (NaN: rejected)."""
        from render.batch import work_items

        k, r = np.divmod(np.arange(self.K * self.R), self.R)
        state_index = k * self.nodes + t
        rows = self.runner.run(work_items(X, state_index, r, self.seed))
        frame = rows.assign(state_index=state_index, sample_index=r)
        frame[[f"x{i}" for i in range(6)]] = X
        self._frames.append(frame)
        Y = np.array(rows[["y0", "y1", "y2"]], dtype=float)
        Y[~rows["ok"].to_numpy(bool)] = np.nan
        self._progress(t)
        return Y

    def rows(self) -> pd.DataFrame:
        """Every rendered measurement so far, in the replay job's row layout and order
        (``state_index``, ``sample_index``, ``x0..x5`` the true state, the task's columns)."""
        frame = pd.concat(self._frames, ignore_index=True)
        return frame.sort_values(["state_index", "sample_index"], ignore_index=True)
