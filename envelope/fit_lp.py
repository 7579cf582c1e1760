"""The ``lp`` envelope fit: minimum total gap with a diagonally dominant ``Q`` (HiGHS).

Problem (eq:envlp with the errata of paper-notes.md section 6), in standardized coordinates
(:mod:`envelope.features`), for ``M`` points with feature rows ``X: [M, p]``, sizes ``L: [M]``,
weights ``w: [M] >= 0``, lower targets ``lo = L + margin`` and upper targets
``hi = L + max_gap`` (``+inf`` when no gap cap is asked for)::

    minimize    sum_i w_i (x_i' q - L_i)            (= the weighted 1-norm of X q - L)
    subject to  lo_i <= x_i' q <= hi_i               i = 1..M
                Q_kk >= sum_{j != k} t_kj            k = 1..d   (diagonal dominance)
                t_kj >= |Q_kj|                       k < j      (as t_kj >= +-Q_kj)
                |q| <= box, 0 <= t <= box
                q_k = 0                              k odd under a declared mirror

Symmetric diagonal dominance with a non-negative diagonal is a sufficient condition for
``Q >= 0`` (Gershgorin), and it is linear, so the problem is an LP. The objective only depends
on the data through ``X' w``, so the LP has ``p + d (d - 1) / 2`` variables (43 for ``d = 6``) and
``M`` data rows; this is what makes constraint generation (:mod:`envelope.constraint_generation`)
effective. The ``box`` keeps working-set relaxations bounded; the fit reports when it is active.

The solver is HiGHS through ``highspy``. Rows are added incrementally and each solve restarts
dual simplex from the previous optimal basis (a warm start), which is what the working-set
method needs.
"""

from __future__ import annotations

from importlib import metadata

import highspy
import numpy as np

from envelope.features import monomial_pairs, n_features

SOLVER = f"HiGHS (highspy {metadata.version('highspy')}), dual simplex"


def _new_highs() -> highspy._core._Highs:
    """A silent HiGHS instance.

    The ``highspy.Highs`` wrapper installs Python callbacks whose set-up prints a licence banner
    on stdout, which would end up in the CLI output; the core object has the same methods.
    """
    h = highspy._core._Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("primal_feasibility_tolerance", 1e-10)
    h.setOptionValue("dual_feasibility_tolerance", 1e-10)
    return h


class LpEnvelopeModel:
    """The ``lp`` problem above, built once; data rows are added with :meth:`add_points`.

    Parameters
    ----------
    d : number of state coordinates.
    cost : ``[p]`` objective vector ``X' w`` over *all* points of the fit (not only those added).
    box : bound on ``|q|`` and ``t``.
    zero : ``[p]`` mask of coefficients fixed at zero (a declared symmetry), or ``None``.
    """

    name = "lp"

    def __init__(
        self, d: int, cost: np.ndarray, box: float = 1e4, zero: np.ndarray | None = None
    ) -> None:
        self.d = d
        self.p = n_features(d)
        iu, ju = monomial_pairs(d)
        off = np.flatnonzero(iu != ju)
        n_t = off.size
        self._h = _new_highs()
        n = self.p + n_t
        lower = np.concatenate([np.full(self.p, -box), np.zeros(n_t)])
        upper = np.full(n, box)
        if zero is not None:
            fixed = np.flatnonzero(np.asarray(zero, dtype=bool))
            lower[fixed] = upper[fixed] = 0.0
        costs = np.concatenate([np.asarray(cost, dtype=float), np.zeros(n_t)])
        self._h.addVars(n, lower, upper)
        self._h.changeColsCost(n, np.arange(n, dtype=np.int32), costs)
        # t_kj - Q_kj >= 0 and t_kj + Q_kj >= 0 with Q_kj = q_kj / 2.
        rows, cols, vals = [], [], []
        r = 0
        for a, k in enumerate(off):
            for sign in (-0.5, 0.5):
                rows += [r, r]
                cols += [self.p + a, k]
                vals += [1.0, sign]
                r += 1
        # Q_kk - sum_{j != k} t_kj >= 0.
        diag = np.flatnonzero(iu == ju)
        for k in range(d):
            rows.append(r)
            cols.append(int(diag[k]))
            vals.append(1.0)
            for a, m in enumerate(off):
                if iu[m] == k or ju[m] == k:
                    rows.append(r)
                    cols.append(self.p + a)
                    vals.append(-1.0)
            r += 1
        self._add_csr(r, np.array(rows), np.array(cols), np.array(vals), np.zeros(r), None)
        self.n_points = 0

    def _add_csr(
        self,
        n_rows: int,
        rows: np.ndarray,
        cols: np.ndarray,
        vals: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray | None,
    ) -> None:
        order = np.argsort(rows, kind="stable")
        starts = np.searchsorted(rows[order], np.arange(n_rows)).astype(np.int32)
        upper = np.full(n_rows, highspy.kHighsInf) if hi is None else hi
        self._h.addRows(
            n_rows,
            np.asarray(lo, dtype=float),
            np.where(np.isfinite(upper), upper, highspy.kHighsInf).astype(float),
            int(order.size),
            starts,
            cols[order].astype(np.int32),
            vals[order].astype(float),
        )

    def add_points(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Add data rows ``lo <= X q <= hi``. ``X: [k, p]``, ``lo, hi: [k]``."""
        k = X.shape[0]
        if k == 0:
            return
        starts = (np.arange(k) * self.p).astype(np.int32)
        idx = np.tile(np.arange(self.p, dtype=np.int32), k)
        self._h.addRows(
            k,
            np.asarray(lo, dtype=float),
            np.where(np.isfinite(hi), hi, highspy.kHighsInf).astype(float),
            k * self.p,
            starts,
            idx,
            np.ascontiguousarray(X, dtype=float).ravel(),
        )
        self.n_points += k

    def solve(self) -> np.ndarray:
        """Solve (warm-started after the first call); return ``q: [p]``.

        Raises
        ------
        ValueError
            When the rows added so far are infeasible (then the full problem is infeasible).
        RuntimeError
            On any other solver status.
        """
        self._h.run()
        status = self._h.getModelStatus()
        if status == highspy.HighsModelStatus.kOptimal:
            return np.asarray(self._h.getSolution().col_value[: self.p], dtype=float)
        text = self._h.modelStatusToString(status)
        if status == highspy.HighsModelStatus.kInfeasible:
            raise ValueError(f"infeasible: HiGHS reports '{text}' with {self.n_points} points")
        raise RuntimeError(f"HiGHS stopped with status '{text}' ({self.n_points} points)")
