"""Starting a network of more keypoints from a trained one (perception/head_transfer.py)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from perception.head_transfer import transfer_weights
from perception.network import KeypointNet
from perception.options import TrainConfig
from perception.train import train
from perception.weights import ModelInfo, load_weights, save_weights
from tests.test_perception import _blob_data


def test_shared_keypoints_keep_their_heatmaps_and_confidences_new_ones_do_not() -> None:
    torch.manual_seed(1)
    init = KeypointNet(2).eval()
    for p in init.parameters():  # away from the fresh initialization everywhere
        p.data.add_(0.05 * torch.randn_like(p))
    torch.manual_seed(2)
    net = KeypointNet(3).eval()
    fresh_new_row = net.head.weight[1].clone()
    transfer_weights(init, ("c", "a"), net, ("a", "new", "c"))
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        a, b = init(x), net(x)
    # "c" (init row 0) is row 2, "a" (init row 1) is row 0; "new" (row 1) is untouched.
    assert torch.equal(b["heatmaps"][:, [2, 0]], a["heatmaps"])
    # (the same weights summed with a zero term in another order: equal to round-off)
    assert torch.allclose(b["confidence_logit"][:, [2, 0]], a["confidence_logit"], atol=1e-6)
    assert torch.equal(net.head.weight[1], fresh_new_row)
    assert torch.equal(net.stage3[1][0].weight, init.stage3[1][0].weight)


def test_a_keypoint_of_the_init_model_missing_from_the_dataset_is_refused() -> None:
    with pytest.raises(ValueError, match="init model keypoint 'z' is not a keypoint"):
        transfer_weights(KeypointNet(2), ("a", "z"), KeypointNet(3), ("a", "b", "c"))


def test_training_starts_from_a_model_of_fewer_keypoints(tmp_path) -> None:
    data = dataclasses.replace(_blob_data(n=32), target_sha256="1" * 64)
    init = tmp_path / "two.safetensors"
    save_weights(init, KeypointNet(2), ModelInfo("keypoint-cnn-v1", ("c", "a"), (128, 128), {}))
    cfg = TrainConfig(init=init, epochs=1, batch_size=8, holdout_fraction=0.25)
    net, history = train(
        data, tmp_path / "run", dataclasses.replace(cfg, max_steps_per_epoch=1), "d"
    )
    assert net.n_keypoints == 3 and len(history) == 1
    # One Adam step moves a weight by about lr: the shared rows are still the init model's.
    trained = load_weights(init)[0].head.weight
    step = 5 * cfg.lr
    assert torch.allclose(net.head.weight[[2, 0]], trained, atol=step)
    assert not torch.allclose(net.head.weight[1], trained[0], atol=step)
    bad = tmp_path / "other.safetensors"
    save_weights(bad, KeypointNet(2), ModelInfo("keypoint-cnn-v1", ("a", "q"), (128, 128), {}))
    with pytest.raises(ValueError, match="other keypoints than the dataset"):
        train(data, tmp_path / "bad", dataclasses.replace(cfg, init=bad), "d")
    assert not (tmp_path / "bad").exists()
