"""The configuration of ``eatraj pipeline``: one TOML file for the whole chain.

The defaults of these dataclasses are the embedded default pipeline (docs/pipeline.md); a TOML
file overrides any key, and the command line overrides ``workers``, ``engine`` and ``scheduler``.
The sections reuse the stages' own schemas, so a table means the same here as in the stage's
command:

- ``model``, ``[scene]`` (render's :class:`render.scene.SceneConfig`: camera, Sun, Earth, noise),
  ``[pnp]``, ``[detector]`` (perception's settings): shared by the measurement job and the
  perception-in-the-loop evaluation, so the sensor that is learned is the sensor that is flown;
- ``[measure]``: the state grid (render's :class:`render.grids.GridConfig`), samples per state,
  seed, shard size;
- ``[envelope]``: the envelope fit's options (:class:`envelope.options.EnvelopeOptions`: those
  of ``eatraj envelope fit`` but ``data`` and ``out``, which are the measure stage's dataset and
  the envelope stage's directory);
- ``[plan]``: the ``lambda_obs`` sweep and the rendezvous scenario
  (:class:`planner.rendezvous_scenario.RendezvousScenario`) and SCvx settings; the scenario's
  Sun is ``scene.sun.direction``;
- ``[evaluate]``: the closed loop (or the replay) of every plan, roll-outs and seed of both
  measurement sources, ``[evaluate.loop]`` the closed loop's settings;
- ``[report]``: figure resolution.

``workers``, ``engine`` and ``scheduler`` say where the jobs run, not what they compute: they are
not part of any stage's identity, so a pipeline can be resumed on a Dask cluster.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from envelope.options import EnvelopeOptions
from envelope.symmetry import AXES
from perception.options import DetectorConfig, PnPConfig
from perception.shipped import DEFAULT_MODEL
from planner.closed_loop import ClosedLoopConfig, check_replan_interval
from planner.rendezvous_scenario import RENDEZVOUS_SCVX, RendezvousScenario
from planner.scvx_settings import SCvxSettings
from render.grids import GridConfig, states_from_grid
from render.options import check_job_fields
from render.scene import SceneConfig


@dataclass(frozen=True)
class PipelineGrid(GridConfig):
    """``[measure.grid]``: render's grid with the pipeline's defaults. Spherical shells over the
    ranges the rendezvous visits (it starts at 23.3 m and ends on the 10 m keep-out sphere), every
    azimuth (plans with the learned envelope also fly through ``y < 0``), elevations up to
    +-60 degrees (plans with a sharper sensor flew at 63-66 degrees, where an envelope measured
    up to 30 degrees only extrapolates; the plan stage flags plans beyond the measured ones), Sun angles 0 to 180 degrees (default Sun ``-x``), and two
    velocities per axis: 3 x 8 x 5 positions x 8 velocities = 960 states."""

    kind: Literal["spherical", "cartesian", "list"] = "spherical"
    range_m: list[float] = field(default_factory=lambda: [10.0, 17.5, 25.0])
    azimuth_deg: list[float] = field(default_factory=lambda: [45.0 * k for k in range(8)])
    elevation_deg: list[float] = field(default_factory=lambda: [-60.0, -30.0, 0.0, 30.0, 60.0])
    vx: list[float] = field(default_factory=lambda: [-0.15, 0.15])
    vy: list[float] = field(default_factory=lambda: [-0.15, 0.15])
    vz: list[float] = field(default_factory=lambda: [-0.15, 0.15])


@dataclass(frozen=True)
class PipelineEnvelope(EnvelopeOptions):
    """``[envelope]``: the envelope fit's options (:class:`envelope.options.EnvelopeOptions`,
    those of ``eatraj envelope fit`` without ``data`` and ``out``) and defaults (20% held out)
    with these changes: the envelope is calibrated (``calibrate``: the central ``lsq`` fit scaled
    by split conformal on calibration states, so that ``P(||z|| <= Lambda(x)) >= 1 - alpha`` for
    a state drawn like the measured ones; docs/envelope.md) in each of four cells, near (below
    15 m) or far and lit (Sun angle below 90 degrees) or not, with the largest cell scale (the
    plans seek the near lit states where ``Lambda`` is smallest, and one scale over the whole
    grid left those under-covered), mirror-symmetric in ``z`` (the
    default Sun lies in the x-y plane; a declared axis along which the Sun has a component is
    refused), and the per-state size is the 95% ``quantile`` of ``||z||`` instead of
    the ``max`` (the worst of 16 samples is set by rare PnP outliers, which are more frequent on
    the unlit side, so it exaggerates the lighting against the range; docs/pipeline.md has both
    outcomes); the quadratic is in the position only, because the image does not depend on the
    velocity and velocity coefficients fitted to sample noise let the planner lower ``Lambda``
    (even below 0) by choosing velocities; no lsq comparison fit (a diagnostic, not needed
    downstream); and grid states whose samples were all rejected (the sensor sees nothing there,
    e.g. the unlit target far away) are left out of the fit and counted in the envelope stage's
    summary, instead of stopping the pipeline."""

    form: Literal["lp", "lsq"] = "lsq"
    estimators: list[str] = field(default_factory=lambda: ["quantile"])
    coords: list[str] = field(default_factory=lambda: ["x0", "x1", "x2"])
    compare: bool = False
    empty_states: Literal["error", "drop"] = "drop"
    calibrate: bool = True
    calibration_range_edges_m: list[float] = field(default_factory=lambda: [15.0])
    calibration_sun_edges_deg: list[float] = field(default_factory=lambda: [90.0])
    symmetry: list[str] = field(default_factory=lambda: ["z"])


@dataclass(frozen=True)
class MeasureStageConfig:
    """``[measure]``: the measurement job over a state grid (``eatraj measure``'s job)."""

    grid: PipelineGrid = field(default_factory=PipelineGrid)
    samples_per_state: int = 16
    root_seed: int = 1
    shard_size: int = 64
    range_edges_m: list[float] = field(default_factory=lambda: [10.0, 15.0, 20.0, 26.0])

    def __post_init__(self) -> None:
        check_job_fields(self)


SAFE_KEEPOUT_DELTA = 0.01
"""The pipeline's per-plan probability of entering the keep-out sphere (``[plan] safe_keepout``)."""


@dataclass(frozen=True)
class PlanStageConfig:
    """``[plan]``: one rendezvous plan per ``lambda_obs`` with the learned envelope; the
    ``[plan.scenario]`` and ``[plan.scvx]`` tables are those of ``eatraj plan rendezvous``.

    ``within_measured_range`` (default true) sets ``scenario.max_range``, when it is not given,
    to the largest range of the measure grid: the learned envelope is an extrapolation beyond it,
    and plans that fly there to lower ``Lambda`` meet a sensor worse than predicted.

    ``safe_keepout`` (default true) sets ``scenario.keepout_delta``, when it is not given, to
    :data:`SAFE_KEEPOUT_DELTA`: the plans hold the chance margin of the rendered sensor's error
    model (docs/rendezvous.md "Safe keep-out"); false plans without a margin."""

    lambda_obs: list[float] = field(default_factory=lambda: [0.0, 1.0, 2.0, 3.0])
    scenario: RendezvousScenario = field(default_factory=RendezvousScenario)
    scvx: SCvxSettings = field(default_factory=lambda: RENDEZVOUS_SCVX)
    within_measured_range: bool = True
    safe_keepout: bool = True

    def __post_init__(self) -> None:
        if not self.safe_keepout and self.scenario.keepout_delta is not None:
            raise ValueError("safe_keepout = false contradicts scenario.keepout_delta; drop one")
        if not self.lambda_obs:
            raise ValueError("lambda_obs: give at least one value")
        if any(v < 0 for v in self.lambda_obs) or len(set(self.lambda_obs)) != len(self.lambda_obs):
            raise ValueError(f"lambda_obs must be distinct and >= 0, got {self.lambda_obs}")


@dataclass(frozen=True)
class EvaluateStageConfig:
    """``[evaluate]``: fly every plan with (a) measurements from the envelope's output sets and
    (b) perception in the loop (render + CNN + PnP at the true state of every node of every
    roll-out). ``mode = "closed_loop"`` (default): the closed loop of :mod:`planner.closed_loop`
    (``[evaluate.loop]``: estimator, gate, LQR, disturbances), ``loop_envelope_rollouts`` for
    (a), rendered in batches of ``chunk_size`` per node on a persistent pool; ``"replay"``: the
    truth follows the plan and only the observer runs (``envelope_rollouts`` for (a), the
    measurement job in shards of ``shard_size`` for (b)). ``replan_interval`` (closed loop
    only; absent: off): every that many nodes each roll-out re-solves its plan from its estimate
    (:mod:`planner.replan`). docs/closed-loop.md."""

    mode: Literal["closed_loop", "replay"] = "closed_loop"
    envelope_rollouts: int = 10_000
    loop_envelope_rollouts: int = 2000
    perception_rollouts: int = 50
    seed: int = 2
    shard_size: int = 150
    chunk_size: int = 25
    loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    replan_interval: int | None = None

    def __post_init__(self) -> None:
        if self.replan_interval is not None:
            check_replan_interval(self.replan_interval)
        if min(self.envelope_rollouts, self.loop_envelope_rollouts, self.perception_rollouts) < 2:
            raise ValueError(
                "envelope_rollouts, loop_envelope_rollouts and perception_rollouts must be at "
                "least 2"
            )
        if self.seed < 0:
            raise ValueError("seed must be non-negative")
        if self.shard_size < 1 or self.chunk_size < 1:
            raise ValueError("shard_size and chunk_size must be at least 1")


@dataclass(frozen=True)
class ReportStageConfig:
    """``[report]``: figure resolution."""

    dpi: int = 110

    def __post_init__(self) -> None:
        if not 30 <= self.dpi <= 600:
            raise ValueError(f"dpi must lie in [30, 600], got {self.dpi}")


@dataclass(frozen=True)
class PipelineConfig:
    """Options of ``eatraj pipeline`` (see the module docstring and docs/pipeline.md)."""

    model: Path | None = None
    scene: SceneConfig = field(default_factory=SceneConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    measure: MeasureStageConfig = field(default_factory=MeasureStageConfig)
    envelope: PipelineEnvelope = field(default_factory=PipelineEnvelope)
    plan: PlanStageConfig = field(default_factory=PlanStageConfig)
    evaluate: EvaluateStageConfig = field(default_factory=EvaluateStageConfig)
    report: ReportStageConfig = field(default_factory=ReportStageConfig)
    workers: int = 2
    engine: Literal["local", "dask"] = "local"
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise ValueError("workers must be non-negative (0: in this process)")
        sun = np.asarray(self.scene.sun.direction, dtype=float)
        planned = np.asarray(self.plan.scenario.sun, dtype=float)
        default = np.asarray(RendezvousScenario().sun, dtype=float)
        if not np.array_equal(planned, default) and not _parallel(planned, sun):
            raise ValueError(
                "plan.scenario.sun differs from scene.sun.direction; the pipeline plans with the "
                "Sun it renders: set scene.sun.direction only"
            )
        chance = self.plan.safe_keepout or self.plan.scenario.keepout_delta is not None
        if chance and self.evaluate.loop.estimator != "kalman":
            raise ValueError(
                "the plans' keep-out margin models the Kalman filter: set evaluate.loop.estimator "
                '= "kalman" or plan.safe_keepout = false'
            )
        for axis in self.envelope.symmetry:
            component = sun[AXES[axis][0]]  # the position coordinate the mirror flips
            if abs(component) > 1e-9 * np.linalg.norm(sun):
                raise ValueError(
                    f"envelope.symmetry: a mirror in {axis} needs the Sun in the plane "
                    f"{axis} = 0, but scene.sun.direction has {axis} = {component:g}; "
                    "drop the axis from envelope.symmetry"
                )

    @property
    def model_path(self) -> Path:
        """The keypoint network weights (default: the shipped model)."""
        return Path(self.model) if self.model is not None else DEFAULT_MODEL

    @property
    def scenario(self) -> RendezvousScenario:
        """The rendezvous scenario with the rendered Sun (and, with ``plan.within_measured_range``,
        ``max_range`` at the measure grid's largest range unless the scenario sets one; with
        ``plan.safe_keepout``, ``keepout_delta`` at :data:`SAFE_KEEPOUT_DELTA` unless it sets one)."""
        scenario = dataclasses.replace(self.plan.scenario, sun=tuple(self.scene.sun.direction))
        if self.plan.safe_keepout and scenario.keepout_delta is None:
            scenario = dataclasses.replace(scenario, keepout_delta=SAFE_KEEPOUT_DELTA)
        if self.plan.within_measured_range and scenario.max_range is None:
            states = states_from_grid(self.measure.grid)
            max_range = float(np.max(np.linalg.norm(states[:, :3], axis=1)))
            scenario = dataclasses.replace(scenario, max_range=max_range)
        return scenario


def _parallel(a: np.ndarray, b: np.ndarray) -> bool:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return bool(na > 0 and nb > 0 and np.allclose(a / na, b / nb, atol=1e-9))
