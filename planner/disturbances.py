"""Disturbances of the closed-loop rendezvous: process noise, thruster errors, initial error.

Problem and notation. The truth follows the exact-ZOH Clohessy-Wiltshire model of
:mod:`planner.cw` driven by the *applied* acceleration and a disturbance acceleration, both held
over each step::

    x_{t+1} = A x_t + B (u_act_t + w_t),       x_0 = xbar_0 + e_0,     xhat_0 = xbar_0

- ``w_t ~ N(0, sigma_a^2 I_3)`` (``accel_sigma``, m/s^2 per axis), independent per step: the
  differential perturbations between two spacecraft 10-25 m apart. Default ``2e-6 m/s^2``, sized
  from differential drag at the orbit of the default mean motion (``n = 0.00113 1/s``, a 6,780 km
  orbit radius, ~400 km altitude): ``0.5 rho v^2 Cd d(A/m)`` with ``rho = 3e-12 kg/m^3``
  (moderate solar activity), ``v = 7.67 km/s``, ``Cd = 2.2`` and a ballistic-coefficient
  difference ``d(A/m) = 0.01 m^2/kg`` gives 1.9e-6 m/s^2; solar radiation pressure with the same
  area-to-mass difference adds ``4.56e-6 N/m^2 * 1.5 * 0.01 = 7e-8 m/s^2``. (Both are nearly
  constant over a 5 minute approach; white noise of the same size is the usual filter model.)
- Thruster execution error: ``u_act = (1 + s_m g_1) u + s_p ||u|| (g_perp)``, with ``g_1 ~ N(0,1)``
  a magnitude error (``magnitude_sigma``, default 1%, typical of cold-gas and monopropellant
  RCS) and ``g_perp`` a standard normal vector projected onto the plane perpendicular to ``u``
  (pointing error, small-angle, ``pointing_sigma_rad`` per perpendicular axis, default 1 degree).
  Its covariance given the command is (:func:`execution_covariance`)::

      Sigma_u(u) = s_m^2 u u' + s_p^2 (||u||^2 I - u u')

- Initial estimate error ``e_0 ~ N(0, P0)``; default ``P0 = diag(0.2^2 I_3, 0.002^2 I_3)``
  (0.2 m and 2 mm/s per axis: a relative navigation hand-over at ~25 m).

Randomness: every roll-out's draws come from its own row of blocks drawn from
``SeedSequence([seed, DISTURBANCE_TAG, run_index, stream])`` (``stream`` 0: initial error,
1: process noise, 2: thruster errors), so results are reproducible, the sources are independent,
and a roll-out's draws do not depend on the number of roll-outs. The tag keeps these streams
apart from the render jobs' ``SeedSequence([seed, state_index, sample_index])`` and the envelope
measurements' ``SeedSequence([seed, run_index])`` with the same ``seed`` (a ``SeedSequence``
ignores trailing zeros, so ``[s, 0]`` and ``[s, 0, 0]`` are the same stream).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STREAM_INITIAL, STREAM_PROCESS, STREAM_THRUSTER = 0, 1, 2
DISTURBANCE_TAG = 0x44495354
"""Second word of the disturbance streams' seed ("DIST" in ASCII)."""

DEFAULT_P0_DIAG = (0.04, 0.04, 0.04, 4e-6, 4e-6, 4e-6)
"""Diagonal of the default ``P0`` (m^2 and m^2/s^2)."""


@dataclass(frozen=True)
class Disturbances:
    """Disturbance sizes (see the module docstring for the defaults and their sources).

    Attributes
    ----------
    accel_sigma : ``sigma_a`` in m/s^2 per axis (process noise).
    magnitude_sigma : relative thruster magnitude error (1-sigma).
    pointing_sigma_rad : thruster pointing error in rad (1-sigma per perpendicular axis).
    P0 : ``[6, 6]`` covariance of the initial estimate error (row-major nested list).
    """

    accel_sigma: float = 2e-6
    magnitude_sigma: float = 0.01
    pointing_sigma_rad: float = float(np.deg2rad(1.0))
    P0: list[list[float]] = field(default_factory=lambda: np.diag(DEFAULT_P0_DIAG).tolist())

    def __post_init__(self) -> None:
        for key in ("accel_sigma", "magnitude_sigma", "pointing_sigma_rad"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be nonnegative and finite, got {value}")
        P0 = np.asarray(self.P0, dtype=float)
        if P0.shape != (6, 6) or not np.isfinite(P0).all():
            raise ValueError(f"P0 must be a finite 6 x 6 matrix, got {list(P0.shape)}")
        if not np.allclose(P0, P0.T, rtol=0, atol=1e-12 * max(1.0, np.abs(P0).max())):
            raise ValueError("P0 must be symmetric")
        if np.linalg.eigvalsh(P0)[0] < -1e-12 * max(1.0, np.abs(P0).max()):
            raise ValueError("P0 must be positive semidefinite")

    @property
    def P0_array(self) -> np.ndarray:
        """``P0: [6, 6]``."""
        return np.asarray(self.P0, dtype=float)

    @classmethod
    def none(cls) -> Disturbances:
        """No disturbance at all (truth = plan with a perfect sensor)."""
        return cls(0.0, 0.0, 0.0, np.zeros((6, 6)).tolist())


def _rng(seed: int, run_index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, DISTURBANCE_TAG, run_index, stream]))


@dataclass(frozen=True)
class DisturbanceDraws:
    """All random draws of ``R`` roll-outs over ``T`` steps.

    Attributes
    ----------
    e0 : ``[R, 6]`` initial estimate errors (``x_0 = xbar_0 + e0``).
    w : ``[R, T, 3]`` process-noise accelerations (m/s^2).
    g_mag : ``[R, T]`` standard normals of the thruster magnitude error.
    g_dir : ``[R, T, 3]`` standard normals of the pointing error (projected on use).
    """

    e0: np.ndarray
    w: np.ndarray
    g_mag: np.ndarray
    g_dir: np.ndarray


def draw(
    dist: Disturbances, rollouts: int, steps: int, seed: int, run_index: int
) -> DisturbanceDraws:
    """Draw every disturbance of ``rollouts`` roll-outs over ``steps`` steps (module docstring)."""
    P0 = dist.P0_array
    w0, V0 = np.linalg.eigh(P0)
    F0 = V0 * np.sqrt(np.maximum(w0, 0.0))  # P0 = F0 F0'
    e0 = _rng(seed, run_index, STREAM_INITIAL).standard_normal((rollouts, 6)) @ F0.T
    w = dist.accel_sigma * _rng(seed, run_index, STREAM_PROCESS).standard_normal(
        (rollouts, steps, 3)
    )
    g = _rng(seed, run_index, STREAM_THRUSTER).standard_normal((rollouts, steps, 4))
    return DisturbanceDraws(e0=e0, w=w, g_mag=g[..., 0], g_dir=g[..., 1:])


def apply_execution_error(
    dist: Disturbances, U: np.ndarray, g_mag: np.ndarray, g_dir: np.ndarray
) -> np.ndarray:
    """Applied accelerations ``u_act: [R, 3]`` for commands ``U: [R, 3]`` (module docstring).

    ``g_mag: [R]``, ``g_dir: [R, 3]`` are one step's draws.
    """
    norm = np.linalg.norm(U, axis=-1, keepdims=True)
    unit = U / np.maximum(norm, 1e-300)
    g_perp = g_dir - np.sum(g_dir * unit, axis=-1, keepdims=True) * unit
    return U * (1.0 + dist.magnitude_sigma * g_mag[:, None]) + (
        dist.pointing_sigma_rad * norm * g_perp
    )


def execution_covariance(dist: Disturbances, U: np.ndarray) -> np.ndarray:
    """``Sigma_u(u) = s_m^2 u u' + s_p^2 (||u||^2 I - u u')`` for ``U: [R, 3]``; ``[R, 3, 3]``."""
    uu = U[:, :, None] * U[:, None, :]
    sq = np.sum(U * U, axis=-1)[:, None, None]
    return dist.magnitude_sigma**2 * uu + dist.pointing_sigma_rad**2 * (sq * np.eye(3) - uu)
