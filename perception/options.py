"""Settings of the perception stages, importable without torch or OpenCV (for the CLI schemas).

- :class:`AugmentConfig`: training augmentations (:mod:`perception.augment`).
- :class:`TrainConfig`: training (:mod:`perception.train`).
- :class:`PnPConfig`: the pose solver and the outlier-rejection rule (:mod:`perception.pnp`).
- :class:`DetectorConfig`: the zoom-in second pass of the detector (:mod:`perception.detector`).
- :class:`MeasureConfig`: the measurement job over a state grid (``eatraj measure``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from render.grids import GridConfig
from render.options import check_job_fields
from render.scene import SceneConfig

PNP_METHODS = ("sqpnp", "epnp")
PNP_REFINEMENTS = ("weighted", "lm")
CONFIDENCES = ("heatmap", "learned")
VIEW_COMBINATIONS = ("consensus", "median")


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the random augmentations (all sampled uniformly)."""

    rotate_deg: float = 180.0
    scale: tuple[float, float] = (0.9, 1.1)
    shift_px: float = 6.0
    zoom_probability: float = 0.5
    zoom_fill: tuple[float, float] = (0.55, 0.8)
    zoom_jitter: float = 0.08
    zoom_max: float = 5.0
    gain: tuple[float, float] = (0.7, 1.4)
    gamma: tuple[float, float] = (0.8, 1.25)
    noise_std: tuple[float, float] = (0.0, 0.03)

    def __post_init__(self) -> None:
        if not 0 < self.scale[0] <= self.scale[1]:
            raise ValueError("scale must be an increasing pair of positive numbers")
        if not 0 < self.zoom_fill[0] <= self.zoom_fill[1] <= 1:
            raise ValueError("zoom_fill must be an increasing pair in (0, 1]")
        if not 0 <= self.zoom_probability <= 1 or self.zoom_max < 1:
            raise ValueError("zoom_probability must be in [0, 1] and zoom_max >= 1")
        if not 0 < self.gain[0] <= self.gain[1] or not 0 < self.gamma[0] <= self.gamma[1]:
            raise ValueError("gain and gamma must be increasing pairs of positive numbers")
        if self.rotate_deg < 0 or self.shift_px < 0 or min(self.noise_std) < 0:
            raise ValueError("rotate_deg, shift_px and noise_std must be non-negative")


@dataclass(frozen=True)
class TrainConfig:
    """Training options (``eatraj perception train`` and ``data/configs/train_*.toml``).

    ``data`` is the render dataset directory (``--data``); it is not part of the resume hash
    (the dataset's manifest hash is). ``init`` starts from the weights of a model file
    (fine-tuning) instead of a random initialisation.
    """

    data: Path | None = None
    init: Path | None = None
    epochs: int = 20
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    holdout_fraction: float = 0.1
    seed: int = 0
    js_weight: float = 1.0
    conf_weight: float = 0.5
    conf_tol_px: float = 2.0
    threads: int = 1
    max_steps_per_epoch: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError("epochs must be at least 1")
        if self.batch_size < 2:
            raise ValueError("batch_size must be at least 2")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError("lr must be positive and weight_decay non-negative")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError("holdout_fraction must be in (0, 1)")
        if self.threads < 1:
            raise ValueError("threads must be at least 1")
        if self.max_steps_per_epoch < 0:
            raise ValueError("max_steps_per_epoch must be >= 0 (0 = whole epoch)")


@dataclass(frozen=True)
class PnPConfig:
    """Settings of the pose solver and of the rejection rule (see :mod:`perception.pnp`).

    ``refine``: ``"weighted"``, confidence-weighted robust (Cauchy, scale ``robust_px``)
    refinement on the RANSAC inliers, or ``"lm"``, OpenCV's unweighted Levenberg-Marquardt only.
    """

    method: str = "sqpnp"
    conf_min: float = 0.1
    min_points: int = 5
    ransac_px: float = 3.0
    ransac_iterations: int = 100
    max_reproj_px: float = 2.0
    range_min_m: float = 1.0
    range_max_m: float = 200.0
    refine: str = "weighted"
    robust_px: float = 1.0

    def __post_init__(self) -> None:
        if self.method not in PNP_METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {list(PNP_METHODS)}")
        if self.refine not in PNP_REFINEMENTS:
            raise ValueError(f"refine: {self.refine!r} is not one of {list(PNP_REFINEMENTS)}")
        if not self.robust_px > 0:
            raise ValueError("robust_px must be positive")
        if not 0.0 <= self.conf_min <= 1.0:
            raise ValueError("conf_min must be in [0, 1]")
        if self.min_points < 4:
            raise ValueError("min_points must be at least 4")
        if self.ransac_px <= 0 or self.max_reproj_px <= 0:
            raise ValueError("ransac_px and max_reproj_px must be positive")
        if self.ransac_iterations < 1:
            raise ValueError("ransac_iterations must be at least 1")
        if not 0 < self.range_min_m < self.range_max_m:
            raise ValueError("need 0 < range_min_m < range_max_m")


@dataclass(frozen=True)
class DetectorConfig:
    """Decoding, zoom-in and multi-view settings of the detector (:mod:`perception.detector`).

    ``window`` is the half-width (heatmap cells) of the local soft-argmax around each peak;
    0 means the global soft-argmax of training (see :func:`perception.network.local_soft_argmax`).
    ``zoom_fill`` and ``view_angles_deg`` define the second pass's views, one per (fill,
    angle) pair: each view centres the pass-1 box, rotates it in-plane by the angle and, when
    the target is small, scales the box to fill that fraction of the frame. The default, fills
    ``(0.55, 0.7)`` at the single angle 0, is two zoomed views, run only on images whose target
    gets zoomed at one of the fills: with the shipped (phase-7) model on its two validation sets
    (seeds 7002, 7003) the well-lit median position error was 1.57% and 1.52% of range with the
    one fill 0.55 (the default before), 1.49% and 1.33% with ``(0.55, 0.7)``; one fill of 0.65
    or 0.7 instead lowers the poorly lit acceptance (a fuller zoom cuts off keypoints that the
    first pass placed too far in). Rotated views are the other option: with the phase-4 model
    three angles ``(-12, 0, 12)`` lowered the well-lit error from 1.75% and 1.70% to 1.50% and
    1.52% at 3.6 times the detector's time (with phase 7: 1.51% and 1.50%).
    ``combine``: ``"consensus"`` (per keypoint, the views within ``agreement_px`` of the most
    confident one, averaged; :func:`perception.detector.combine_views`) or ``"median"``. The
    plain average of two disagreeing views is a plausible wrong point: on the pipeline's
    measure grid it more than doubled the estimates off by over 20% of range, consensus did not.
    ``confidence``: ``"heatmap"``, the probability mass of the heatmap within ``max(window, 1)``
    cells of its peak (:func:`perception.network.peak_mass`), or ``"learned"``, the sigmoid of
    the network's confidence head.
    """

    window: int = 2
    confidence: str = "learned"
    zoom_fill: tuple[float, ...] = (0.55, 0.7)
    zoom_max: float = 5.0
    min_zoom: float = 1.25
    view_angles_deg: tuple[float, ...] = (0.0,)
    combine: str = "consensus"
    agreement_px: float = 1.0
    batch_size: int = 256

    def __post_init__(self) -> None:
        if not self.zoom_fill or not all(0 < f <= 1 for f in self.zoom_fill):
            raise ValueError("zoom_fill must hold 1 or more fills in (0, 1]")
        if self.zoom_max < 1 or self.min_zoom < 1:
            raise ValueError("zoom_max and min_zoom must be >= 1")
        if self.batch_size < 1:
            raise ValueError("batch_size must be at least 1")
        if self.window < 0:
            raise ValueError("window must be non-negative (0: global soft-argmax)")
        if self.combine not in VIEW_COMBINATIONS:
            raise ValueError(f"combine: {self.combine!r} is not one of {list(VIEW_COMBINATIONS)}")
        if not self.agreement_px > 0:
            raise ValueError("agreement_px must be positive")
        if self.confidence not in CONFIDENCES:
            raise ValueError(f"confidence: {self.confidence!r} is not one of {list(CONFIDENCES)}")
        if not self.view_angles_deg or not all(abs(a) <= 45.0 for a in self.view_angles_deg):
            raise ValueError("view_angles_deg must hold 1 or more angles within +-45 degrees")


@dataclass(frozen=True)
class MeasureConfig:
    """Options of ``eatraj measure`` (TOML keys; see docs/perception.md).

    ``model`` defaults to the shipped ``data/models/keypoint_cnn.safetensors``. ``workers``,
    ``engine`` and ``scheduler`` choose how the work runs and are not part of the job's
    identity (a job can be resumed with another engine or worker count).
    """

    model: Path | None = None
    grid: GridConfig = field(default_factory=GridConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    samples_per_state: int = 10
    root_seed: int = 1
    shard_size: int = 64
    keep_images: bool = False
    image_compression: int = 1
    range_edges_m: list[float] = field(default_factory=lambda: [8.0, 16.0, 24.0, 32.0, 40.0])
    pnp: PnPConfig = field(default_factory=PnPConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    workers: int = 1
    engine: Literal["local", "dask"] = "local"
    scheduler: str | None = None

    def __post_init__(self) -> None:
        check_job_fields(self)
