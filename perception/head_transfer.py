"""Starting a network of more keypoints from a trained one: the shared keypoints' heads by name.

A target's keypoint set may grow (``data/target/keypoints_13.json`` adds two array corners to the
11 of ``target.json``). A network for the larger set ``names: [K]`` starts from a trained network
of ``init_names: [K0]``, ``K0 < K``, every one of them in ``names``: the encoder and decoder are
copied, and of the two layers whose size is ``K``

- the heatmap head ``Conv2d(48, K, 1)`` (weight ``[K, 48, 1, 1]``, bias ``[K]``),
- the confidence head ``Linear(2 c3 + K, K)`` (weight ``[K, 2 c3 + K]``: pooled features, then one
  column per keypoint's heatmap peak; bias ``[K]``),

the rows (and the confidence head's peak columns) of a shared keypoint are copied from the row of
the same name; a new keypoint keeps the fresh network's initialization (seeded by the caller). A
shared keypoint's confidence weights on a new keypoint's peak are zero, so the new network starts
with the trained one's heatmaps, coordinates and confidences of every shared keypoint.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from perception.network import KeypointNet

_HEADS = ("head.weight", "head.bias", "confidence.weight", "confidence.bias")


def transfer_weights(
    init_net: KeypointNet, init_names: Sequence[str], net: KeypointNet, names: Sequence[str]
) -> None:
    """Copy ``init_net`` into ``net`` in place (module docstring).

    Parameters
    ----------
    init_net
        The trained network, ``K0`` keypoints.
    init_names
        Its keypoint names ``[K0]``, in heatmap order.
    net
        The network to start, ``K`` keypoints (its fresh initialization is kept for the new ones).
    names
        Its keypoint names ``[K]``, a superset of ``init_names``.

    Raises
    ------
    ValueError
        A keypoint of ``init_names`` is not in ``names``, a name list does not match its
        network's keypoint count, or the networks' widths differ.
    """
    if (init_net.n_keypoints, net.n_keypoints) != (len(init_names), len(names)):
        raise ValueError(
            f"networks of {init_net.n_keypoints} and {net.n_keypoints} keypoints, names for "
            f"{len(init_names)} and {len(names)}"
        )
    missing = [n for n in init_names if n not in names]
    if missing:
        raise ValueError(f"init model keypoint {missing[0]!r} is not a keypoint of the dataset")
    if init_net.width != net.width:
        raise ValueError(f"init model widths {init_net.width} differ from {net.width}")
    src, dst = init_net.state_dict(), net.state_dict()  # dst shares the parameters' storage
    rows = torch.tensor([list(names).index(n) for n in init_names])
    pooled = dst["confidence.weight"].shape[1] - len(names)
    with torch.no_grad():
        for key, value in src.items():
            if key not in _HEADS:
                dst[key].copy_(value)
        dst["head.weight"][rows] = src["head.weight"]
        dst["head.bias"][rows] = src["head.bias"]
        dst["confidence.bias"][rows] = src["confidence.bias"]
        conf = dst["confidence.weight"]
        conf[rows, pooled:] = 0.0
        conf[rows, :pooled] = src["confidence.weight"][:, :pooled]
        conf[rows[:, None], pooled + rows[None, :]] = src["confidence.weight"][:, pooled:]
