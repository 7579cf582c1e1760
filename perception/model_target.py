"""Which target a keypoint model was trained on: its content hash, and the refusal of a mismatch.

A model file's provenance records ``target_sha256``, the :attr:`render.target.Target.sha256` of
the target its training sets were rendered from (the SHA-256 of ``data/target/target.json`` for
the shipped models; of the target file with its mesh, material and keypoint files otherwise).
Measuring with a model trained on another target is refused before anything is written. A model
without the field predates it and is taken as trained on the shipped default target.
"""

from __future__ import annotations

from pathlib import Path

from perception.weights import ModelInfo
from render.target import DEFAULT_TARGET, Target, load_target

TARGET_FIELD = "target_sha256"


def model_target_sha256(info: ModelInfo) -> str:
    """The target hash a model records (the default target's for files without one)."""
    recorded = info.provenance.get(TARGET_FIELD)
    return str(recorded) if recorded else load_target(DEFAULT_TARGET).sha256


def check_model_target(path: Path, info: ModelInfo, target: Target) -> None:
    """Raise ``ValueError`` (one line) unless the model ``path`` was trained on ``target``."""
    trained = model_target_sha256(info)
    if trained != target.sha256:
        raise ValueError(
            f"model {path} was trained on another target (target sha256 {trained[:12]}, this "
            f"scene's target {target.name!r} is {target.sha256[:12]}); train a model for it "
            "with `eatraj perception build` or set [scene] target to the model's target"
        )
