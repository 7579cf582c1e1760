"""Settings of the SCvx solver (:mod:`planner.scvx`), importable without cvxpy.

They are also the ``[scvx]`` table of command configs, so this module stays light: the
solver names are checked against the installed solvers when :class:`planner.scvx.SCvx` is
built.
"""

from __future__ import annotations

from dataclasses import dataclass

from convex.options import at_least_one, check_fields, positive, positive_number


@dataclass(frozen=True)
class SCvxSettings:
    """SCvx parameters (defaults: the SCvx paper's recommended values where it gives them).

    Attributes
    ----------
    penalty : weight of the exact 1-norm penalties on virtual control and slack
        (the paper's ``lambda3``; sec:scvx_imp uses 1e3).
    trust_region : initial ``Delta``, the bound on ``||u_t - ubar_t||_inf`` in *scaled* input
        units (``u / u_scale``, so its unit follows the problem's scale).
    trust_region_min, trust_region_max : bounds of ``Delta``; falling below the minimum stops.
    rho0, rho1, rho2 : ratio-test thresholds, ``rho0 < rho1 < rho2``.
    shrink, grow : trust-region factors (``> 1``).
    tol_feasibility : bound on ``max |E v|`` (scaled state units, ``/ x_scale``) and ``max s``
        (the constraints' own, dimensionless units) for convergence.
    tol_cost : bound on the estimated remaining relative merit decrease (the geometric tail
        of :func:`planner.scvx_rules.certified`): the returned cost is within ``tol_cost``
        (relative) of the limit of the iteration.
    tol_step : bound on the estimated remaining change of any scaled variable: every state
        and input (the end point too) is within ``tol_step`` scales of the limit.
    max_iterations : iteration cap (accepted and rejected steps together).
    solver : primary solver: a cvxpy solver name, or ``"RICCATI"`` (the structured
        interior-point method of :mod:`planner.riccati_ipm`, tried first wherever it is on the
        path and the subproblem has a stage-wise cost; skipped otherwise).
    fallback_solvers : tried in order when the primary does not return ``optimal``.
    qp_solver : tried before ``solver`` when the subproblem is a QP (no cones), e.g. a QP
        solver such as PIQP (``None``: none).
    solver_max_iterations : interior-point/ADMM iteration cap passed to every solver
        (``None``: each solver's default; 60 for ``RICCATI``).
    equilibrate : Clarabel's own data equilibration. Off by default: the subproblem is
        already scaled by ``x_scale``/``u_scale``, and on the rendezvous equilibration raised
        the interior-point iterations per subproblem from about 20 to about 30.
    accept_inaccurate : also accept ``optimal_inaccurate`` subproblem solutions (status policy
        of :func:`convex.solve.solve_path`; default: ``optimal`` only).
    warm_start : let the solvers reuse their previous data/factorization between iterations
        (cvxpy's ``warm_start``).
    extrapolate, extrapolate_window, extrapolate_max : linearize the concave node
        constraints at the Anderson (minimal-polynomial) extrapolation of the last
        ``extrapolate_window`` plain steps (:meth:`planner.scvx.SCvx._extrapolated`), used
        when it moves at most ``extrapolate_max`` times the last step; such a step is kept
        only when it does not raise the merit.
    """

    penalty: float = 1e3
    trust_region: float = 1.0
    trust_region_min: float = 1e-8
    trust_region_max: float = 1e2
    rho0: float = 0.0
    rho1: float = 0.25
    rho2: float = 0.7
    shrink: float = 2.0
    grow: float = 3.2
    tol_feasibility: float = 1e-6
    tol_cost: float = 1e-7
    tol_step: float = 1e-5
    max_iterations: int = 100
    solver: str = "CLARABEL"
    fallback_solvers: tuple[str, ...] = ("SCS",)
    qp_solver: str | None = None
    solver_max_iterations: int | None = None
    equilibrate: bool = False
    accept_inaccurate: bool = False
    warm_start: bool = True
    extrapolate: bool = True
    extrapolate_window: int = 8
    extrapolate_max: float = 1e3

    def __post_init__(self) -> None:
        if not 0 < self.trust_region_min <= self.trust_region <= self.trust_region_max:
            raise ValueError(
                "trust region must satisfy 0 < trust_region_min <= trust_region <= "
                f"trust_region_max, got {self.trust_region_min}, {self.trust_region}, "
                f"{self.trust_region_max}"
            )
        if not self.rho0 < self.rho1 < self.rho2:
            raise ValueError(f"need rho0 < rho1 < rho2, got {self.rho0}, {self.rho1}, {self.rho2}")
        if not (self.shrink > 1 and self.grow > 1):
            raise ValueError(f"shrink and grow must exceed 1, got {self.shrink}, {self.grow}")
        positives = ("penalty", "tol_feasibility", "tol_cost", "tol_step")
        check_fields(self, positives, positive_number, "must be a positive number")
        check_fields(self, ("extrapolate_max",), positive, "must be positive")
        check_fields(self, ("max_iterations",), at_least_one, "must be at least 1")
        if isinstance(self.extrapolate_window, bool) or not (
            isinstance(self.extrapolate_window, int) and self.extrapolate_window >= 2
        ):
            raise ValueError(
                f"extrapolate_window must be an integer >= 2, got {self.extrapolate_window!r}"
            )
        if self.solver_max_iterations is not None and self.solver_max_iterations < 1:
            raise ValueError("solver_max_iterations must be at least 1")
        if not self.solver:
            raise ValueError("solver: give a solver name (RICCATI or a cvxpy solver)")
