"""What every pipeline stage is given: the configuration, the run directory and the sensor.

:class:`Context` is built once per run (:meth:`Context.create`) and passed to each stage
module's ``stage(ctx)``. It holds what several stages share: the resolved rendezvous scenario,
the perception sensor identity (:class:`Sensor`, part of the measure and evaluate keys) and the
measurement job on explicit states (:meth:`Context.measurement_job`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eatraj import stage_outputs
from eatraj.config import config_hash
from eatraj.pipeline_config import PipelineConfig
from perception.options import DetectorConfig, PnPConfig
from planner.rendezvous_scenario import RendezvousScenario
from render.scene import SceneConfig


@dataclass(frozen=True)
class Sensor:
    """What the perception pipeline is: the target and the model (by content), the scene, PnP
    and detector."""

    target_sha256: str
    model_sha256: str
    scene: SceneConfig
    pnp: PnPConfig
    detector: DetectorConfig


def _sha256(path: Path, what: str) -> str:
    if not path.is_file():
        raise OSError(f"{what} not found: {path}")
    return stage_outputs.sha256(path)


@dataclass(frozen=True)
class Context:
    """One pipeline run: ``cfg`` written under ``out``.

    Attributes
    ----------
    cfg : the pipeline configuration.
    out : the run directory (``--out``).
    sensor : the perception sensor's identity (hashed into the job keys).
    scenario : the rendezvous scenario with the rendered Sun (:attr:`PipelineConfig.scenario`).
    jobs : the job directories :meth:`measurement_job` ran in (their files are the outputs of
        the stage whose directory holds them, :meth:`job_dirs`).
    """

    cfg: PipelineConfig
    out: Path
    sensor: Sensor
    scenario: RendezvousScenario
    jobs: list[Path] = field(default_factory=list, compare=False, repr=False)

    @classmethod
    def create(cls, cfg: PipelineConfig, out: Path) -> Context:
        """The context of ``cfg`` under ``out``; reads the target and model files' digests.

        Raises
        ------
        OSError
            If the keypoint model file is missing.
        ValueError
            If the model was trained on another target than the scene's (a bad target is
            refused when the config is resolved).
        """
        from perception.model_target import check_model_target
        from perception.weights import read_info

        target = cfg.scene.load_target()
        model_sha256 = _sha256(cfg.model_path, "keypoint model")
        check_model_target(cfg.model_path, read_info(cfg.model_path), target)
        sensor = Sensor(
            target.sha256,
            model_sha256,
            cfg.scene,
            cfg.pnp,
            cfg.detector,
        )
        return cls(cfg, Path(out), sensor, cfg.scenario)

    def measurement_job(
        self, states: np.ndarray, samples: int, seed: int, shard: int, out: Path
    ) -> Any:
        """The perception measurement job (render, CNN, PnP) on ``states: [N, 6]`` into ``out``;
        returns the job's :class:`render.job.JobResult`."""
        from perception.measure import measure_job
        from render.job import JobSpec

        self.jobs.append(Path(out))
        return measure_job(
            self.cfg, JobSpec(states, samples, seed, shard), out, self.cfg.model_path
        )

    def job_dirs(self, stage_dir: Path) -> list[Path]:
        """The job directories run in under ``stage_dir``."""
        return [job for job in self.jobs if Path(stage_dir) in job.parents]


def job_name(prefix: str, key: Any, states: np.ndarray) -> str:
    """``<prefix>-<12 hex>``: a job directory named by its key and its states ``[N, 6]``."""
    digest = hashlib.sha256(f"{config_hash(key)}:".encode() + states.tobytes()).hexdigest()
    return f"{prefix}-{digest[:12]}"
