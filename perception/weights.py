"""Keypoint-network weights as safetensors, with the architecture and provenance in metadata.

File layout: the network's ``state_dict`` tensors, plus string metadata

- ``format``: ``"eatraj-keypoint-weights"``,
- ``architecture``: the network name (``perception.network.ARCHITECTURE``),
- ``keypoints``: JSON list of keypoint names, in heatmap order,
- ``image_size``: JSON ``[height, width]`` the network was trained on,
- ``provenance``: JSON object (dataset path and manifest hash, seed, epochs, command, metrics).

Loading checks the format tag, the architecture and that every tensor name and shape matches the
network built from the metadata, and raises ``ValueError`` with one clear line otherwise.
Nothing here unpickles anything.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from perception.network import ARCHITECTURE, KeypointNet, build_network

FORMAT = "eatraj-keypoint-weights"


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
        return ModelInfo(
            architecture=meta["architecture"],
            keypoints=tuple(json.loads(meta["keypoints"])),
            image_size=tuple(json.loads(meta["image_size"])),
            provenance=json.loads(meta.get("provenance", "{}")),
        )
    except (KeyError, json.JSONDecodeError, TypeError) as exc:
        raise ValueError(f"{path} has malformed metadata ({exc})") from exc


def load_weights(
    path: Path, expect_architecture: str = ARCHITECTURE
) -> tuple[KeypointNet, ModelInfo]:
    """Load a network from ``path`` in eval mode.

    Raises
    ------
    ValueError
        If the file is corrupted, is not a keypoint weights file, names another architecture
        than ``expect_architecture``, or its tensors do not match the architecture.
    """
    path = Path(path)
    info = read_info(path)
    if info.architecture != expect_architecture:
        raise ValueError(
            f"{path} holds architecture {info.architecture!r}, expected {expect_architecture!r}"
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
            state = {name: fh.get_tensor(name) for name in names}
    except SafetensorError as exc:
        raise ValueError(f"{path} is corrupted ({exc})") from exc
    for name, tensor in state.items():
        if tensor.shape != expected[name].shape:
            raise ValueError(
                f"{path} does not match {info.architecture}: {name} has shape "
                f"{tuple(tensor.shape)}, expected {tuple(expected[name].shape)}"
            )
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
