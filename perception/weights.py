"""Keypoint-network weights as safetensors, with the architecture and provenance in metadata.

File layout: the network's ``state_dict`` tensors, plus string metadata

- ``format``: ``"eatraj-keypoint-weights"``,
- ``architecture``: the network name (``perception.network.ARCHITECTURE``),
- ``keypoints``: JSON list of keypoint names, in heatmap order,
- ``image_size``: JSON ``[height, width]`` the network was trained on,
- ``provenance``: JSON object (dataset path and manifest hash, seed, epochs, command, metrics).
  Two of its fields keep evaluations honest: ``dataset_root_seeds``, the root seeds of every
  render set the weights were trained on (the init model's included), and
  ``selection_root_seeds``, the root seeds of every set used to choose anything about the model
  or its sensor (settings, architecture, epochs); ``perception eval`` refuses both as test seeds.
  :func:`rewrite_provenance` records new ones without touching the tensors.

Loading checks the format tag and the types and bounds of the metadata (at most
:data:`MAX_KEYPOINTS` keypoints, image sides in :data:`IMAGE_SIDE_RANGE`, so a crafted file
cannot size a huge network), the architecture, the keypoints a caller expects, every tensor's
name and shape (read from the header before any tensor is) and that every weight is finite, and
raises ``ValueError`` with one clear line otherwise. Nothing here unpickles anything.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from perception.network import ARCHITECTURE, KeypointNet, build_network

FORMAT = "eatraj-keypoint-weights"
MAX_KEYPOINTS = 256
"""Most keypoints a weights file may declare (the shipped target has 17)."""
IMAGE_SIDE_RANGE = (16, 4096)
"""Smallest and largest image side (pixels) a weights file may declare."""
SELECTION_SEEDS = "selection_root_seeds"
"""Provenance key: root seeds of the sets used for selection (module docstring)."""
SEED_KEYS = ("dataset_root_seeds", SELECTION_SEEDS)
"""Provenance keys that, when present, must be lists of non-negative integer seeds."""


@dataclass(frozen=True)
class ModelInfo:
    """What a weights file says about its network.

    Attributes
    ----------
    architecture
        Network name.
    keypoints
        Keypoint names in heatmap order (``K`` of them).
    image_size
        ``(height, width)`` of the input images.
    provenance
        Training provenance (free-form JSON object).
    """

    architecture: str
    keypoints: tuple[str, ...]
    image_size: tuple[int, int]
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def training_seeds(self) -> list[int]:
        """Root seeds of the training render sets (``dataset_root_seeds``, else the single
        ``dataset_root_seed`` of older files; ``[]`` when neither is recorded)."""
        seeds = self.provenance.get("dataset_root_seeds")
        if seeds is None:
            one = self.provenance.get("dataset_root_seed")
            seeds = [] if one is None else [one]
        return [int(s) for s in seeds]

    @property
    def selection_seeds(self) -> list[int]:
        """Root seeds of the validation sets the model and its sensor were chosen on."""
        return [int(s) for s in self.provenance.get(SELECTION_SEEDS, [])]


def save_weights(path: Path, net: KeypointNet, info: ModelInfo) -> None:
    """Write ``net``'s parameters and ``info`` to ``path`` (via a temporary file, then rename)."""
    if len(info.keypoints) != net.n_keypoints:
        raise ValueError(
            f"{len(info.keypoints)} keypoint names for a network with {net.n_keypoints} heatmaps"
        )
    metadata = {
        "format": FORMAT,
        "architecture": info.architecture,
        "keypoints": json.dumps(list(info.keypoints)),
        "image_size": json.dumps(list(info.image_size)),
        "provenance": json.dumps(info.provenance, sort_keys=True),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    tmp.replace(path)


def read_info(path: Path) -> ModelInfo:
    """Read only the metadata of a weights file; ``ValueError`` if it is not one."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"weights file {path} is a directory, not a file")
    if not path.is_file():
        raise OSError(f"weights file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path} is not an eatraj keypoint weights file (format tag missing)")
    try:
        return info_from_metadata(meta)
    except ValueError as exc:
        raise ValueError(f"{path} has malformed metadata ({exc})") from exc


def _json_field(meta: dict[str, str], key: str, default: str | None = None) -> Any:
    text = meta.get(key, default)
    if text is None:
        raise ValueError(f"'{key}' missing")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"'{key}' is not JSON: {exc}") from exc


def info_from_metadata(meta: dict[str, str]) -> ModelInfo:
    """The :class:`ModelInfo` of a weights file's string metadata, type- and bound-checked.

    Raises
    ------
    ValueError
        Naming the first field that is missing, of the wrong type or out of bounds.
    """
    architecture = meta.get("architecture")
    if not isinstance(architecture, str) or not architecture:
        raise ValueError("'architecture' missing")
    keypoints = _json_field(meta, "keypoints")
    if not isinstance(keypoints, list) or not all(isinstance(k, str) for k in keypoints):
        raise ValueError("'keypoints' must be a list of names")
    if not 1 <= len(keypoints) <= MAX_KEYPOINTS or len(set(keypoints)) != len(keypoints):
        raise ValueError(f"'keypoints' must be 1..{MAX_KEYPOINTS} distinct names")
    size = _json_field(meta, "image_size")
    lo, hi = IMAGE_SIDE_RANGE
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(type(v) is int and lo <= v <= hi for v in size)
    ):
        raise ValueError(f"'image_size' must be [height, width], integers in {lo}..{hi}")
    provenance = _json_field(meta, "provenance", "{}")
    if not isinstance(provenance, dict):
        raise ValueError("'provenance' must be a JSON object")
    for key in SEED_KEYS:
        seeds = provenance.get(key, [])
        if not isinstance(seeds, list) or not all(type(v) is int and v >= 0 for v in seeds):
            raise ValueError(f"'provenance.{key}' must be a list of non-negative integers")
    return ModelInfo(architecture, tuple(keypoints), (size[0], size[1]), provenance)


def rewrite_provenance(path: Path, provenance: dict[str, Any]) -> None:
    """Replace the provenance of the weights file ``path``, keeping its tensors and other
    metadata byte for byte (written to a temporary file, then renamed over ``path``).

    Raises
    ------
    ValueError
        If ``path`` is a symbolic link, is not a keypoint weights file, or the new provenance is
        malformed (checked as :func:`info_from_metadata` does before anything is written).
    """
    path = Path(path)
    if path.is_symlink():
        raise ValueError(f"{path} is a symbolic link; give the weights file itself")
    read_info(path)
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = dict(fh.metadata())
            tensors = {name: fh.get_tensor(name) for name in fh.keys()}
    except SafetensorError as exc:
        raise ValueError(f"{path} is corrupted ({exc})") from exc
    meta["provenance"] = json.dumps(provenance, sort_keys=True)
    info_from_metadata(meta)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    tmp.replace(path)


def load_weights(
    path: Path,
    expect_architecture: str = ARCHITECTURE,
    expect_keypoints: Sequence[str] | None = None,
) -> tuple[KeypointNet, ModelInfo]:
    """Load a network from ``path`` in eval mode.

    ``expect_keypoints``: the keypoint names the caller needs (e.g. the target model's), checked
    before the network is built; ``None`` accepts any.

    Raises
    ------
    ValueError
        If the file is corrupted, is not a keypoint weights file, has malformed metadata, names
        another architecture than ``expect_architecture`` or other keypoints than
        ``expect_keypoints``, its tensors do not match the architecture, or a weight is not
        finite.
    """
    path = Path(path)
    info = read_info(path)
    if info.architecture != expect_architecture:
        raise ValueError(
            f"{path} holds architecture {info.architecture!r}, expected {expect_architecture!r}"
        )
    if expect_keypoints is not None and tuple(info.keypoints) != tuple(expect_keypoints):
        if len(info.keypoints) != len(expect_keypoints):
            raise ValueError(
                f"{path} detects {len(info.keypoints)} keypoints, the target model has "
                f"{len(expect_keypoints)}"
            )
        first = next(
            i
            for i, (a, b) in enumerate(zip(info.keypoints, expect_keypoints, strict=True))
            if a != b
        )
        raise ValueError(
            f"{path} detects other keypoints than the target model (keypoint {first} is "
            f"{info.keypoints[first]!r}, the target's {expect_keypoints[first]!r})"
        )
    net = build_network(info.architecture, len(info.keypoints))
    expected = net.state_dict()
    try:
        with safe_open(str(path), framework="pt") as fh:
            names = set(fh.keys())
            if names != set(expected):
                missing = sorted(set(expected) - names)
                extra = sorted(names - set(expected))
                raise ValueError(
                    f"{path} does not match {info.architecture}: missing {missing[:3]}, "
                    f"unexpected {extra[:3]}"
                )
            for name in sorted(names):
                shape = tuple(fh.get_slice(name).get_shape())
                if shape != tuple(expected[name].shape):
                    raise ValueError(
                        f"{path} does not match {info.architecture}: {name} has shape "
                        f"{shape}, expected {tuple(expected[name].shape)}"
                    )
            state = {name: fh.get_tensor(name) for name in names}
    except SafetensorError as exc:
        raise ValueError(f"{path} is corrupted ({exc})") from exc
    for name, tensor in state.items():
        if tensor.dtype != expected[name].dtype:
            raise ValueError(f"{path}: {name} is {tensor.dtype}, expected {expected[name].dtype}")
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise ValueError(f"{path}: {name} holds non-finite weights (NaN or inf)")
    net.load_state_dict(state)
    net.eval()
    return net, info


def to_inference(net: KeypointNet) -> torch.nn.Module:
    """A copy of ``net`` for fast CPU inference: batch norms folded into the convolutions and
    channels-last memory format (inputs should be ``contiguous(memory_format=channels_last)``).
    """
    from copy import deepcopy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    fast = deepcopy(net).eval()
    for module in fast.modules():
        if (
            isinstance(module, torch.nn.Sequential)
            and len(module) == 3
            and isinstance(module[0], torch.nn.Conv2d)
            and isinstance(module[1], torch.nn.BatchNorm2d)
        ):
            module[0] = fuse_conv_bn_eval(module[0], module[1])
            module[1] = torch.nn.Identity()
    return fast.to(memory_format=torch.channels_last)
