"""What a keypoint model file records about how it was made (its ``provenance``).

A trained model records its dataset, the root seeds of every render set its training used
(``dataset_root_seeds``, with those of the model it started from) and of the validation sets it
or its sensor settings were chosen on (``selection_root_seeds``), the options and the command
(:func:`training_provenance`); a built model adds the target's content hash, the seeds of
every curriculum phase and of its evaluation, and the build's ``selection_seeds`` to
``selection_root_seeds`` (:func:`build_provenance`). ``perception eval``
refuses test seeds found there (:func:`perception.eval_protocol.check_eval_seeds`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

MODEL_PROVENANCE_KEYS = (
    "dataset",
    "dataset_root_seeds",
    "selection_root_seeds",
    "dataset_manifest_hash",
    "command",
    "init",
)
"""The provenance keys an eval summary repeats (``model_provenance``)."""


def training_provenance(
    cfg: Any,
    data: Any,
    history: list[dict],
    selection_seeds: list[int] | None,
    *,
    config: dict[str, Any],
    command: str,
    version: str,
) -> dict[str, Any]:
    """The provenance of a model trained with ``cfg`` (:class:`perception.options.TrainConfig`,
    resolved as ``config``) on ``data`` (:class:`perception.dataset.RenderDataset`):
    dataset, its root seeds and the selection seeds (each with the init model's), ``command``,
    the training ``history`` and the package ``version``."""
    from perception.weights import SELECTION_SEEDS, read_info
    from render.manifest import Dataset

    manifest = Dataset.read_manifest(Path(cfg.data))
    seeds = [int(manifest["job"]["root_seed"])]
    selection = set(selection_seeds or [])
    if cfg.init is not None:
        init_info = read_info(cfg.init)
        seeds += init_info.training_seeds
        selection |= set(init_info.selection_seeds)
    return {
        "dataset": str(cfg.data),
        "dataset_manifest_hash": data.manifest_hash,
        "dataset_root_seed": manifest["job"]["root_seed"],
        "dataset_root_seeds": seeds,
        SELECTION_SEEDS: sorted(selection),
        "init": None if cfg.init is None else str(cfg.init),
        "dataset_rows": len(data.images),
        "target_sha256": data.target_sha256 or None,
        "config": config,
        "command": command,
        "history": history,
        "version": version,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def build_provenance(
    provenance: dict[str, Any],
    target: Any,
    phases: list[dict[str, Any]],
    eval_seeds: list[int],
    selection_seeds: list[int],
) -> dict[str, Any]:
    """A built model's provenance: the last phase's ``provenance`` with the target's content
    hash (``target``: :class:`render.target.Target`), ``build``, the ``phases`` (name, seeds,
    epochs, rows) and the evaluation's root seeds, and the build's ``selection_seeds`` added to
    ``selection_root_seeds``."""
    from perception.model_target import TARGET_FIELD
    from perception.weights import SELECTION_SEEDS

    chosen = sorted(set(provenance.get(SELECTION_SEEDS, [])) | set(selection_seeds))
    return provenance | {
        SELECTION_SEEDS: chosen,
        TARGET_FIELD: target.sha256,
        "build": {"target": target.name, "phases": phases, "eval_root_seeds": eval_seeds},
    }


def model_provenance(info: Any) -> dict[str, Any]:
    """The :data:`MODEL_PROVENANCE_KEYS` of a model's ``info`` (``None`` where absent)."""
    return {k: info.provenance.get(k) for k in MODEL_PROVENANCE_KEYS}
