"""Keypoint network, soft-argmax decoding, weights files, augmentations, training determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from perception.augment import augment_batch
from perception.dataset import KeypointData
from perception.detector import align_labelings, combine_views
from perception.evaluate import state_dependence
from perception.model_target import TARGET_FIELD
from perception.network import (
    KeypointNet,
    cells_to_pixels,
    local_soft_argmax,
    peak_mass,
    soft_argmax,
)
from perception.options import AugmentConfig, TrainConfig
from perception.train import predict, train
from perception.weights import ModelInfo, load_weights, read_info, save_weights, to_inference
from render.target import load_target

torch.set_num_threads(2)


def _blob_data(n: int = 96, k: int = 3, seed: int = 0) -> KeypointData:
    """Images with one coloured disc per keypoint: a learnable synthetic keypoint task."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(16, 112, size=(n, k, 2)).astype(np.float32)
    images = np.zeros((n, 128, 128, 3), np.uint8)
    yy, xx = np.mgrid[:128, :128]
    colours = np.array([[255, 40, 40], [40, 255, 40], [40, 40, 255]])
    for i in range(n):
        for j in range(k):
            images[i][(xx - uv[i, j, 0]) ** 2 + (yy - uv[i, j, 1]) ** 2 < 12] = colours[j]
    return KeypointData(
        images, uv, np.ones((n, k), bool), np.arange(n), ("a", "b", "c")[:k], np.eye(3)
    )


def test_soft_argmax_recovers_a_peak_with_sub_cell_accuracy() -> None:
    h = w = 32
    logits = torch.full((1, 2, h, w), -1e4)
    logits[0, 0, 10, 7] = 0.0
    logits[0, 1, 20, 5] = logits[0, 1, 20, 6] = 0.0  # two equal cells: halfway between
    uv, prob = soft_argmax(logits)
    assert torch.allclose(uv[0, 0], torch.tensor([7.0, 10.0]))
    assert torch.allclose(uv[0, 1], torch.tensor([5.5, 20.0]))
    assert torch.allclose(prob.sum(dim=(2, 3)), torch.ones(1, 2))
    assert torch.allclose(cells_to_pixels(torch.tensor([0.0, 31.0])), torch.tensor([1.5, 125.5]))
    # Two modes: the global expectation falls between them, the local one on the stronger.
    bimodal = torch.full((1, 1, h, w), -1e4)
    bimodal[0, 0, 4, 4], bimodal[0, 0, 24, 20] = 0.0, 0.5
    assert soft_argmax(bimodal)[0][0, 0, 0] > 10.0
    assert torch.allclose(local_soft_argmax(bimodal, 2)[0, 0], torch.tensor([20.0, 24.0]))


def test_peak_mass_separates_sharp_from_diffuse_heatmaps() -> None:
    logits = torch.full((1, 3, 32, 32), -1e4)
    logits[0, 0, 10, 10] = 0.0  # one sharp cell
    logits[0, 1] = 0.0  # flat (peak in the middle): 25 of 1024 cells in the window
    logits[0, 1, 16, 16] = 1e-6
    logits[0, 2, 4, 4], logits[0, 2, 24, 24] = 0.0, 0.1  # two equal-ish modes
    _, prob = soft_argmax(logits)
    mass = peak_mass(prob, 2)[0]
    assert mass[0] == pytest.approx(1.0)
    assert mass[1] == pytest.approx(25 / 1024)
    assert 0.45 < mass[2] < 0.55
    assert (mass <= 1.0 + 1e-6).all()


def test_views_are_brought_to_one_labeling_before_the_median() -> None:
    rng = np.random.default_rng(0)
    twin = np.array([1, 0, 3, 2, 4])  # 0<->1, 2<->3, 4 its own twin
    uv = rng.uniform(0, 128, size=(2, 1, 5, 2)).repeat(3, axis=1)
    conf = rng.uniform(size=(2, 1, 5)).repeat(3, axis=1)
    expected_uv, expected_conf = uv[:, 0].copy(), conf[:, 0].copy()
    uv[0, 1], conf[0, 1] = uv[0, 1][twin], conf[0, 1][twin]  # view 1 of image 0: other labels
    uv[1, 2] += 0.3  # a small disagreement is not a relabelling
    align_labelings(uv, conf, twin)
    assert np.allclose(uv[0], expected_uv[0]) and np.allclose(conf[0], expected_conf[0])
    assert np.allclose(uv[1, :2], expected_uv[1]) and np.allclose(uv[1, 2], expected_uv[1] + 0.3)


def test_network_shapes_gradients_and_fast_copy_agree() -> None:
    net = KeypointNet(11).eval()
    x = torch.rand(2, 3, 128, 128)
    out = net(x)
    assert out["heatmaps"].shape == (2, 11, 32, 32)
    assert out["uv"].shape == (2, 11, 2) and out["confidence_logit"].shape == (2, 11)
    net.train()
    out = net(x)
    (out["uv"].sum() + out["confidence_logit"].sum()).backward()
    assert all(p.grad is not None for p in net.parameters())
    net.eval()
    with torch.inference_mode():
        ref = net(x)["uv"]
        fast = to_inference(net)(x.contiguous(memory_format=torch.channels_last))["uv"]
    assert torch.allclose(ref, fast, atol=1e-3)


def test_weights_roundtrip_and_bad_files(tmp_path) -> None:
    net = KeypointNet(3).eval()
    info = ModelInfo("keypoint-cnn-v1", ("a", "b", "c"), (128, 128), {"seed": 3})
    path = tmp_path / "m.safetensors"
    save_weights(path, net, info)
    loaded, got = load_weights(path)
    assert got == info and read_info(path).provenance == {"seed": 3}
    x = torch.rand(1, 3, 128, 128)
    with torch.inference_mode():
        assert torch.equal(loaded(x)["uv"], net(x)["uv"])

    corrupted = tmp_path / "corrupted.safetensors"
    corrupted.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="corrupted|not a readable"):
        load_weights(corrupted)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a weights file at all")
    with pytest.raises(ValueError, match="not a readable"):
        load_weights(garbage)
    other_arch = tmp_path / "other.safetensors"
    save_weights(other_arch, net, ModelInfo("resnet-99", ("a", "b", "c"), (128, 128)))
    with pytest.raises(ValueError, match="architecture 'resnet-99'"):
        load_weights(other_arch)
    mismatched = tmp_path / "mismatched.safetensors"
    save_weights(
        mismatched, KeypointNet(4), ModelInfo("keypoint-cnn-v1", tuple("abcd"), (128, 128))
    )
    meta_wrong = {
        "format": "eatraj-keypoint-weights",
        "architecture": "keypoint-cnn-v1",
        "keypoints": '["a", "b", "c"]',
        "image_size": "[128, 128]",
    }
    tensors = {k: v.contiguous() for k, v in KeypointNet(4).state_dict().items()}
    save_file(tensors, str(mismatched), metadata=meta_wrong)
    with pytest.raises(ValueError, match="has shape"):
        load_weights(mismatched)
    with pytest.raises(OSError, match="not found"):
        load_weights(tmp_path / "missing.safetensors")


def test_augmentation_moves_labels_with_the_pixels() -> None:
    data = _blob_data(n=8)
    x = torch.from_numpy(data.images).permute(0, 3, 1, 2).float() / 255
    cfg = AugmentConfig(gain=(1.0, 1.0), gamma=(1.0, 1.0), noise_std=(0.0, 0.0))
    gen = torch.Generator().manual_seed(5)
    out, uv, vis = augment_batch(
        x, torch.from_numpy(data.uv), torch.from_numpy(data.visible), cfg, gen
    )
    yy, xx = torch.meshgrid(torch.arange(128.0), torch.arange(128.0), indexing="ij")
    for i in range(8):
        for j in range(3):
            if not vis[i, j]:
                continue
            near = ((xx - uv[i, j, 0]) ** 2 + (yy - uv[i, j, 1]) ** 2 < 16).float()
            w = out[i, j] * near
            centroid = torch.stack([(w * xx).sum(), (w * yy).sum()]) / w.sum()
            assert torch.linalg.norm(centroid - uv[i, j]) < 0.5
    gen2 = torch.Generator().manual_seed(5)
    again = augment_batch(x, torch.from_numpy(data.uv), torch.from_numpy(data.visible), cfg, gen2)
    assert torch.equal(again[0], out)


def test_training_is_deterministic_resumes_and_learns(tmp_path) -> None:
    data = _blob_data()
    cfg = TrainConfig(epochs=2, batch_size=16, lr=3e-3, holdout_fraction=0.25, seed=1)
    net_a, hist_a = train(data, tmp_path / "a", cfg, "digest")
    cfg1 = TrainConfig(epochs=1, batch_size=16, lr=3e-3, holdout_fraction=0.25, seed=1)
    train(data, tmp_path / "b", cfg1, "digest")
    # Resume the one-epoch run to two epochs: checkpoint of epoch 1 is picked up.
    net_b, hist_b = train(data, tmp_path / "b", cfg, "digest")
    for (name, a), b in zip(net_a.state_dict().items(), net_b.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert hist_a[-1]["train_loss"] == hist_b[-1]["train_loss"]
    assert hist_a[-1]["train_loss"] < hist_a[0]["first_loss"]
    with pytest.raises(ValueError, match="different configuration"):
        train(data, tmp_path / "b", cfg, "other-digest")
    uv, conf = predict(net_a, data.images[:4])
    assert uv.shape == (4, 3, 2) and conf.shape == (4, 3) and np.all((conf >= 0) & (conf <= 1))


def test_detector_options_are_checked() -> None:
    from perception.options import DetectorConfig

    with pytest.raises(ValueError, match="confidence"):
        DetectorConfig(confidence="sharpness")
    with pytest.raises(ValueError, match="view_angles_deg"):
        DetectorConfig(view_angles_deg=())
    with pytest.raises(ValueError, match="view_angles_deg"):
        DetectorConfig(view_angles_deg=(0.0, 90.0))
    with pytest.raises(ValueError, match="zoom_fill"):
        DetectorConfig(zoom_fill=())
    with pytest.raises(ValueError, match="zoom_fill"):
        DetectorConfig(zoom_fill=(0.55, 1.2))
    with pytest.raises(ValueError, match="combine"):
        DetectorConfig(combine="mean")
    with pytest.raises(ValueError, match="agreement_px"):
        DetectorConfig(agreement_px=0.0)


def test_consensus_averages_agreeing_views_and_drops_the_odd_one() -> None:
    uv = np.zeros((1, 3, 2, 2))
    conf = np.array([[[0.5, 0.9], [0.8, 0.2], [0.3, 0.1]]])  # [B, V, K]
    uv[0, :, 0] = [[10.0, 10.0], [10.4, 10.0], [14.0, 10.0]]  # view 2 took another point
    uv[0, :, 1] = [[50.0, 50.0], [53.0, 50.0], [50.2, 50.4]]  # view 1 is off, view 0 anchors
    got_uv, got_conf = combine_views(uv, conf, agreement_px=1.0)
    assert np.allclose(got_uv[0, 0], [10.2, 10.0]) and np.isclose(got_conf[0, 0], 0.65)
    assert np.allclose(got_uv[0, 1], [50.1, 50.2]) and np.isclose(got_conf[0, 1], 0.5)
    # A wide agreement radius is the plain average.
    wide_uv, wide_conf = combine_views(uv, conf, agreement_px=100.0)
    assert np.allclose(wide_uv, uv.mean(axis=1)) and np.allclose(wide_conf, conf.mean(axis=1))


def test_two_fill_views_are_the_median_of_each_fill_and_skip_large_targets() -> None:
    from perception.detector import KeypointDetector
    from perception.options import DetectorConfig
    from perception.shipped import DEFAULT_MODEL
    from render.scene import Scene

    scene = Scene()
    try:
        far, near = (scene.render(np.array([-r, 0.4 * r, 0.2 * r]), 5).image for r in (30.0, 8.0))
    finally:
        scene.close()
    images = np.stack([far, near])

    def detect(fills: tuple[float, ...]) -> np.ndarray:
        return KeypointDetector(DEFAULT_MODEL, DetectorConfig(zoom_fill=fills)).detect(images)

    (uv_a, conf_a), (uv_b, conf_b), (uv_ab, conf_ab) = (
        detect(f) for f in ((0.55,), (0.7,), (0.55, 0.7))
    )
    det = KeypointDetector(DEFAULT_MODEL)
    with torch.inference_mode():
        pass_1 = det._run(torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0)
    views = np.stack([uv_a[:1], uv_b[:1]], axis=1)
    confs = np.stack([conf_a[:1], conf_b[:1]], axis=1)
    align_labelings(views, confs, det.twin)
    # The far target: zoomed at both fills; the views differ, and most keypoints agree.
    gap = np.linalg.norm(views[0, 0] - views[0, 1], axis=-1)
    assert gap.min() > 0 and np.median(gap) < 1.0
    expected_uv, expected_conf = combine_views(views, confs, DetectorConfig().agreement_px)
    assert np.allclose(uv_ab[:1], expected_uv, atol=1e-4)
    assert np.allclose(conf_ab[:1], expected_conf, atol=1e-5)
    # The near target fills the frame: no zoom at either fill, pass 1 is kept.
    for uv, conf in ((uv_a, conf_a), (uv_ab, conf_ab)):
        assert np.allclose(uv[1], pass_1[0][1].numpy(), atol=1e-4)
        assert np.allclose(conf[1], pass_1[1][1].numpy(), atol=1e-5)


def test_state_dependence_compares_dark_with_lit_and_far_with_near() -> None:
    def group(rel: float | None, acc: float) -> dict:
        return {
            "n": 10,
            "kp_median_px": 1.0,
            "kp_p90_px": 2.0,
            "acceptance": acc,
            "rel_median": rel,
            "rel_p90": None if rel is None else 3 * rel,
        }

    metrics = {
        "well_lit": group(0.01, 0.99),
        "poorly_lit": group(0.025, 0.90),
        "by_range": [
            {"range_m": [8.0, 16.0], "all": group(0.01, 0.98)},
            {"range_m": [16.0, 24.0], "all": group(0.02, 0.97)},
            {"range_m": [32.0, 40.0], "all": group(None, 0.0)},
        ],
    }
    dep = state_dependence(metrics)
    lit = dep["poorly_vs_well_lit"]
    assert lit["rel_median_ratio"] == pytest.approx(2.5)
    assert lit["rel_p90_ratio"] == pytest.approx(2.5)
    assert lit["kp_median_ratio"] == pytest.approx(1.0)
    assert lit["acceptance_drop"] == pytest.approx(0.09)
    far = dep["far_vs_near"]
    assert far["ranges_m"] == [[32.0, 40.0], [8.0, 16.0]]
    assert far["rel_median_ratio"] is None and far["acceptance_drop"] == pytest.approx(0.98)


def test_init_model_without_a_target_field_counts_as_trained_on_the_default_target(
    tmp_path,
) -> None:
    # A model file without target_sha256 predates the field and was trained on the default
    # target: on a default-target dataset its keypoints must be the dataset's (no relabelling
    # allowance of a model trained on another target).
    data = dataclasses.replace(_blob_data(n=32), target_sha256=load_target().sha256)
    cfg = dict(epochs=1, batch_size=8, holdout_fraction=0.25, max_steps_per_epoch=1)
    for name, provenance, refused in (
        ("legacy", {}, True),
        ("default", {TARGET_FIELD: load_target().sha256}, True),
        ("other", {TARGET_FIELD: "0" * 64}, False),
    ):
        init = tmp_path / f"{name}.safetensors"
        info = ModelInfo("keypoint-cnn-v1", ("x", "y", "z"), (128, 128), provenance)
        save_weights(init, KeypointNet(3), info)
        run = tmp_path / name
        if refused:
            with pytest.raises(ValueError, match="other keypoints than the dataset"):
                train(data, run, TrainConfig(init=init, **cfg), "digest")
            assert not run.exists()
        else:  # fine-tuning a model of another target onto this one's keypoints
            _, history = train(data, run, TrainConfig(init=init, **cfg), "digest")
            assert len(history) == 1
