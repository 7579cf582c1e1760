"""Keypoint detection on camera images: a full-frame pass, then a zoomed pass (or several views).

Pass 1 runs the network on the whole image and gives coarse keypoints ``uv_1: [B, K, 2]``.
Pass 2 (with a single view at angle 0: only for images whose target gets zoomed) warps the image
once per angle of ``view_angles_deg`` (default one view, angle 0):
centred on the box of ``uv_1``, rotated in-plane by the angle and, when the target is small (the
box is below ``zoom_fill`` of the frame by more than ``min_zoom``), scaled so that the box fills
``zoom_fill`` of the frame (scale at most ``zoom_max``). Each view's keypoints are mapped back with
the inverse warp (:func:`perception.augment.unmap_points`); several views are combined by a
per-keypoint median (coordinates and confidences). The zoom makes the heatmaps see a far target at
several times its pixel size. Extra rotated views average out part of the network's pixel error
at the cost of one network pass each: with the phase-4 model on its two validation sets
(docs/perception.md) three views at -12, 0 and 12 degrees lowered the well-lit position error
from 1.75% and 1.70% of range (one view) to 1.50% and 1.52%; with the dark-scene model from 2.69%
to 2.51%; three views cost 3.6 times the detector's time of one. The network is trained on
such views (:mod:`perception.augment`: zooms and rotations).

The target is nearly symmetric (:mod:`perception.symmetry`), so two views can answer with the
two labelings; each view is brought to the labeling of the first before the median (swap every
keypoint with its twin when that fits the first view better).

Confidence (``confidence``): by default (``"learned"``) the sigmoid of the network's confidence
head, trained on visibility from pooled features; ``"heatmap"`` is the probability mass of each
heatmap within the decoding window around its peak (:func:`perception.network.peak_mass`: near 1
for one sharp peak, low for a dark, hidden or ambiguous keypoint). With the dark-scene model on
its validation renders the learned head (threshold 0.1) had 6.6% of the well-lit images rejected,
mostly for fewer than five confident keypoints, the heatmap mass (threshold 0.3) 0.2%; but the
heatmap mass also accepts gross PnP outliers on dark images (see docs/perception.md).

Images are uint8 ``[B, H, W, 3]`` with ``H = W`` equal to the size the network was trained on.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from perception.augment import rotation, unmap_points, warp_images, zoom_parameters
from perception.network import cells_to_pixels, local_soft_argmax, peak_mass
from perception.options import DetectorConfig
from perception.symmetry import twin_indices
from perception.weights import ModelInfo, load_weights, to_inference
from render.target import load_target


def _twins(info: ModelInfo) -> np.ndarray:
    """Twin indices ``[K]`` of the model's keypoints (identity if not the shipped target's)."""
    target = load_target()
    if tuple(info.keypoints) != tuple(target.keypoint_names):
        return np.arange(len(info.keypoints))
    return twin_indices(target.keypoints)


def align_labelings(uv: np.ndarray, conf: np.ndarray, twin: np.ndarray) -> None:
    """Relabel views to the labeling of view 0, in place; ``uv: [B, V, K, 2]``, ``conf: [B, V, K]``.

    A view is relabelled (keypoint ``k`` takes its twin's estimate) when that brings its
    keypoints closer to view 0's on average.
    """
    ref = uv[:, :1]
    same = np.linalg.norm(uv - ref, axis=-1).mean(axis=-1)
    swapped = np.linalg.norm(uv[:, :, twin] - ref, axis=-1).mean(axis=-1)
    swap = swapped < same
    uv[swap] = uv[swap][:, twin]
    conf[swap] = conf[swap][:, twin]


class KeypointDetector:
    """A trained keypoint network ready for CPU inference (batch norms folded, channels last).

    Parameters
    ----------
    model_path
        Weights file (:mod:`perception.weights`).
    config
        Zoom-in settings.
    """

    def __init__(self, model_path: Path, config: DetectorConfig | None = None) -> None:
        net, self.info = load_weights(Path(model_path))
        self.net = to_inference(net)
        self.config = config or DetectorConfig()
        self.twin = _twins(self.info)

    @classmethod
    def from_network(
        cls, net: torch.nn.Module, info: ModelInfo, config: DetectorConfig | None = None
    ) -> KeypointDetector:
        """Wrap an in-memory network (e.g. right after training)."""
        self = cls.__new__(cls)
        self.net, self.info = to_inference(net), info
        self.config = config or DetectorConfig()
        self.twin = _twins(info)
        return self

    @property
    def image_size(self) -> tuple[int, int]:
        """``(height, width)`` the network expects."""
        return tuple(self.info.image_size)

    def _run(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(x.contiguous(memory_format=torch.channels_last))
        uv = out["uv"].float()
        if self.config.window:
            uv = cells_to_pixels(local_soft_argmax(out["heatmaps"].float(), self.config.window))
        if self.config.confidence == "heatmap":
            return uv, peak_mass(out["prob"].float(), max(self.config.window, 1))
        return uv, torch.sigmoid(out["confidence_logit"]).float()

    @torch.inference_mode()
    def detect(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints ``uv: [B, K, 2]`` (pixels) and confidences ``[B, K]`` of uint8 images.

        Raises
        ------
        ValueError
            If the images are not ``[B, H, W, 3]`` uint8 of the network's size.
        """
        images = np.asarray(images)
        h, w = self.image_size
        if images.ndim != 4 or images.shape[1:] != (h, w, 3) or images.dtype != np.uint8:
            raise ValueError(
                f"images must be uint8 [B, {h}, {w}, 3] for this model, got "
                f"{images.dtype} {list(images.shape)}"
            )
        uvs, confs = [], []
        for start in range(0, len(images), self.config.batch_size):
            chunk = images[start : start + self.config.batch_size]
            x = torch.from_numpy(np.ascontiguousarray(chunk)).permute(0, 3, 1, 2).float() / 255.0
            uv_1, conf_1 = self._run(x)
            uv, conf = uv_1.numpy(), conf_1.numpy()
            fill = torch.full((len(x),), self.config.zoom_fill)
            scale, _ = zoom_parameters(uv_1, w, fill, self.config.zoom_max)
            zoom = scale >= self.config.min_zoom
            # The single unrotated view of an unzoomed image would repeat pass 1: skip it.
            views = zoom.numpy() | (tuple(self.config.view_angles_deg) != (0.0,))
            if views.any():
                s = torch.where(zoom, scale, torch.ones_like(scale))[views]
                uv[views], conf[views] = self._views(x[views], uv_1[views], s)
            uvs.append(uv)
            confs.append(conf)
        return np.concatenate(uvs), np.concatenate(confs)

    def _views(
        self, x: torch.Tensor, uv_1: torch.Tensor, scale: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pass 2 on images ``x: [B, 3, S, S]`` around the pass-1 keypoints ``uv_1: [B, K, 2]``
        at zoom ``scale: [B]``: the median over the views of ``uv: [B, K, 2]`` and confidences
        ``[B, K]``."""
        cfg, b, size = self.config, len(x), x.shape[-1]
        # Centre the box (the zoom's shift at the chosen scale), then rotate about the centre.
        centre = 0.5 * (uv_1.amin(dim=1) + uv_1.amax(dim=1))
        shift = -scale[:, None] * (centre - (size - 1) / 2.0)
        uv_v, conf_v = [], []
        for angle in cfg.view_angles_deg:
            theta = torch.full((b,), math.radians(angle))
            d = torch.einsum("bij,bj->bi", rotation(theta), shift)
            uv, conf = self._run(warp_images(x, theta, scale, d))
            uv_v.append(unmap_points(uv, theta, scale, d, size).numpy())
            conf_v.append(conf.numpy())
        uv_all, conf_all = np.stack(uv_v, axis=1), np.stack(conf_v, axis=1)
        align_labelings(uv_all, conf_all, self.twin)
        return np.median(uv_all, axis=1), np.median(conf_all, axis=1)
