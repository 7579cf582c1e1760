"""The training curriculum of a keypoint sensor: phases of (render set, training settings).

A build config (TOML, ``data/configs/build_*.toml``) lists ``[[phases]]``. Phase ``i`` renders
its training set from a render config (``render``: a ``eatraj render`` TOML file, with
``render_options`` deep-merged over it) and trains on it (``train``: a ``perception train`` TOML
file, with ``train_options`` merged over it), starting from the weights of phase ``i - 1``
(phase 1 from ``init``, or from scratch). The build's ``[scene]`` table (the target above all)
is merged into every phase's scene and into the evaluation's, so one target reaches every set;
``eval_options`` are ``perception eval`` options; ``selection_seeds`` the validation seeds the
build's settings were chosen on (recorded in the built model, refused as eval seeds).

Progress and ETA: every stage (a phase's render, its training, the evaluation) has a cost
weight (:func:`stage_weights`: rendered rows, ``TRAIN_WEIGHT`` per trained sample and epoch,
``EVAL_WEIGHT`` per evaluated sample, in units of one rendered sample); the ETA is the measured
rate over the weights done so far (their seconds over every run of the build, from its time
ledger, :mod:`perception.build_timing`) times the weight left.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TRAIN_WEIGHT = 4.0
"""Cost of one training sample-epoch relative to one rendered sample (CPU, 2 cores, measured
roughly on this machine class: about 3 ms per render and 10-15 ms per trained sample)."""
EVAL_WEIGHT = 3.0
"""Cost of one evaluated sample (render, three CNN views, PnP) relative to a rendered sample."""


@dataclass(frozen=True)
class Phase:
    """One curriculum phase (a ``[[phases]]`` table)."""

    name: str
    render: Path | None = None
    render_options: Any = None
    train: Path | None = None
    train_options: Any = None
    init: Path | None = None

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c in "-_" for c in self.name):
            raise ValueError(f"phase name {self.name!r}: use letters, digits, '-' and '_'")
        for key in ("render_options", "train_options"):
            if getattr(self, key) is not None and not isinstance(getattr(self, key), dict):
                raise ValueError(f"phase {self.name}: {key} must be a table")


@dataclass(frozen=True)
class BuildConfig:
    """Options of ``eatraj perception build`` (TOML keys; see docs/perception.md)."""

    phases: list[Phase] = field(default_factory=list)
    scene: Any = None
    evaluate: bool = True
    eval_options: Any = None
    selection_seeds: list[int] = field(default_factory=list, metadata={"omit_if_default": True})
    workers: int = 2

    def __post_init__(self) -> None:
        if not self.phases:
            raise ValueError("phases: give at least one [[phases]] table")
        names = [p.name for p in self.phases]
        if len(set(names)) != len(names):
            raise ValueError("phases: names must be distinct")
        if any(p.init is not None for p in self.phases[1:]):
            raise ValueError("phases: only the first phase may set init (later ones continue)")
        for key in ("scene", "eval_options"):
            if getattr(self, key) is not None and not isinstance(getattr(self, key), dict):
                raise ValueError(f"{key} must be a table")
        if self.workers < 0:
            raise ValueError("workers must be non-negative")
        seeds = self.selection_seeds
        if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
            raise ValueError(f"selection_seeds {seeds}: give distinct non-negative root seeds")


def merge(base: dict[str, Any], over: dict[str, Any] | None) -> dict[str, Any]:
    """``base`` with ``over`` merged in, tables recursively (neither input is modified)."""
    out = copy.deepcopy(base)
    for key, value in (over or {}).items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def with_scene(values: dict[str, Any], scene: dict[str, Any] | None) -> dict[str, Any]:
    """A command's option table with the build's ``[scene]`` merged into its ``scene``."""
    return merge(values, {"scene": scene} if scene else None)


def stage_weights(
    render_rows: list[int], train_rows: list[int], epochs: list[int], eval_rows: int
) -> list[tuple[str, int, float]]:
    """The stages ``(kind, phase index, weight)`` in running order (module docstring)."""
    stages: list[tuple[str, int, float]] = []
    for i, (r, t, e) in enumerate(zip(render_rows, train_rows, epochs, strict=True)):
        stages += [("render", i, float(r)), ("train", i, TRAIN_WEIGHT * t * e)]
    if eval_rows:
        stages.append(("eval", len(render_rows), EVAL_WEIGHT * eval_rows))
    return stages


def eta_seconds(elapsed_s: float, done: float, total: float) -> float:
    """Seconds left at the measured rate (``nan`` before any weight is done)."""
    if done <= 0:
        return math.nan
    return elapsed_s / done * max(total - done, 0.0)
