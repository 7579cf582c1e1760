"""Parameters of the Dubins-car scenario of sec:case1 (:mod:`planner.dubins_plan`), importable
without cvxpy.

Problem and notation. The car (:class:`planner.dubins.DubinsCar`, ``dt``, ``T`` steps) starts
at ``x_0 = (1, 1, -pi, 0, 0, 0)`` and must reach ``x_r = (0, 0, -pi, 0, 0, 0)``. The sensor is
the light source ``Lambda(x) = K ||C x - y_s|| + r0`` at ``y_s = (1, 0)``. The nominal's weights
``Q`` (PSD) and ``R`` (positive definite), the boxes and the settings of Algorithm 1
(``btr``, :class:`planner.btr_settings.BTRSettings`) are fields here; they are also the
``[scenario]`` table of ``eatraj plan dubins``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from convex.options import at_least_one, check_fields, nonnegative, positive
from planner.btr_settings import Bounds, BTRSettings
from planner.dubins import DubinsCar

if TYPE_CHECKING:
    from planner.sensors import LightSourceSensor

OBSERVER_SUBSPACE = np.eye(6)[:, [0, 1, 3, 4]]
"""The observer corrects position and velocity (:func:`planner.observer.observer_gains`).

The heading and turn rate reach the position output only through the thrust ``u1``: exact
pole placement on a frozen pair gives heading gains that grow like ``1 / |u1|`` and, at the
nodes where the plan coasts or reverses thrust, amplify the measurement noise into errors
three orders of magnitude above the sensor's size (measured: metres of error for a 0.5 mm
sensor). The observer therefore places poles on the position-velocity subsystem, which the
position output always observes; heading and turn rate are propagated with the model
(their error stays zero because the truth tracks the plan and ``xhat_0 = x_0``)."""


@dataclass(frozen=True)
class DubinsScenario:
    """Scenario constants (all documented defaults; the ``[scenario]`` table of ``eatraj plan
    dubins``, with ``btr`` its ``[scenario.btr]`` table)."""

    T: int = 50
    dt: float = 0.2
    x0: tuple[float, ...] = (1.0, 1.0, -np.pi, 0.0, 0.0, 0.0)
    goal: tuple[float, ...] = (0.0, 0.0, -np.pi, 0.0, 0.0, 0.0)
    light: tuple[float, float] = (1.0, 0.0)
    K: float = 5e-4
    r0: float = 1e-4
    pos_limits: tuple[float, float] = (-0.5, 1.5)
    v_max: float = 1.0
    omega_max: float = 1.5
    u1_max: float = 1.0
    u2_max: float = 1.0
    Q: tuple[tuple[float, ...], ...] = tuple(
        tuple(float(v) for v in row) for row in np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1])
    )
    R: tuple[tuple[float, ...], ...] = ((0.1, 0.0), (0.0, 0.1))
    w_goal: float = 1e3
    nominal_iters: int = 30
    btr: BTRSettings = field(default_factory=BTRSettings)

    def __post_init__(self) -> None:
        positives = ("dt", "v_max", "omega_max", "u1_max", "u2_max", "w_goal")
        check_fields(self, positives, positive, "must be > 0")
        check_fields(self, ("K", "r0"), nonnegative, "must be >= 0")
        check_fields(self, ("T",), lambda v: v >= 8, "must be >= 8")
        check_fields(self, ("nominal_iters",), at_least_one, "must be at least 1")
        for name in ("x0", "goal"):
            if len(getattr(self, name)) != 6:
                raise ValueError(f"{name} must have 6 entries, got {list(getattr(self, name))}")
        if not self.pos_limits[0] < self.pos_limits[1]:
            raise ValueError(
                f"pos_limits must be [low, high] with low < high, got {self.pos_limits}"
            )
        Q, R = np.asarray(self.Q, dtype=float), np.asarray(self.R, dtype=float)
        if Q.shape != (6, 6) or R.shape != (2, 2):
            raise ValueError(f"Q must be 6x6 and R 2x2, got {Q.shape} and {R.shape}")
        for name, M, strict in (("Q", Q, False), ("R", R, True)):
            if not np.allclose(M, M.T):
                raise ValueError(f"{name} must be symmetric")
            low = np.linalg.eigvalsh(M)[0]
            if low < -1e-12 or (strict and low <= 0):
                kind = "positive definite" if strict else "positive semidefinite"
                raise ValueError(f"{name} must be {kind} (smallest eigenvalue {low:.3g})")

    def model(self) -> DubinsCar:
        """The car with this step ``dt``."""
        return DubinsCar(self.dt)

    def sensor(self) -> LightSourceSensor:
        """The light-source sensor ``Lambda(x) = K ||C x - y_s|| + r0`` (``y = [px, py]``)."""
        from planner.sensors import LightSourceSensor

        C = np.hstack([np.eye(2), np.zeros((2, 4))])
        return LightSourceSensor(self.K, np.asarray(self.light), self.r0, C)

    def bounds(self) -> Bounds:
        lo, hi = self.pos_limits
        inf = np.inf
        return Bounds(
            x_lo=np.array([lo, lo, -inf, -self.v_max, -self.v_max, -self.omega_max]),
            x_hi=np.array([hi, hi, inf, self.v_max, self.v_max, self.omega_max]),
            u_lo=-np.array([self.u1_max, self.u2_max]),
            u_hi=np.array([self.u1_max, self.u2_max]),
        )
