"""Keypoint detection on camera images: a full-frame pass, then zoomed views of the target.

Pass 1 runs the network on the whole image and gives coarse keypoints ``uv_1: [B, K, 2]``.
Pass 2 warps the image once per view, a view being a pair (fill ``f`` of ``zoom_fill``, angle of
``view_angles_deg``): centred on the box of ``uv_1``, rotated in-plane by the angle and, when the
target is small (the box is below ``f`` of the frame by more than ``min_zoom``), scaled so that
the box fills ``f`` of the frame (scale at most ``zoom_max``). Each view's keypoints are mapped
back with the inverse warp (:func:`perception.augment.unmap_points`); several views are combined
per keypoint, by consensus (:func:`combine_views`, the default) or by the median (coordinates
and confidences). An image whose target is too large to be zoomed at any fill, with the single
angle 0, keeps its pass-1 keypoints (the views would repeat pass 1).

The zoom makes the heatmaps see a far target at several times its pixel size. Views at two
fills (default ``(0.55, 0.7)``) average out part of the network's pixel error, which differs
between two scales of the same target: with the shipped model on its two validation sets
(docs/perception.md) the well-lit position error fell from 1.57% and 1.52% of range (one view
at 0.55) to 1.49% and 1.33% (consensus), at the cost of one more network pass on the zoomed
images. Consensus rather than the plain average, because two views that disagree (one took a
twin keypoint) average to a plausible wrong point that RANSAC keeps. Rotated views
(``view_angles_deg``, e.g. ``(-12, 0, 12)``) do the same with in-plane rotations, less well per
pass. The network is trained on such views (:mod:`perception.augment`: zooms of fill
0.55-0.8 and rotations).

The target is nearly symmetric (:mod:`perception.symmetry`), so two views can answer with the
two labelings; each view is brought to the labeling of the first before they are combined (swap
every keypoint with its twin when that fits the first view better).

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


def combine_views(
    uv: np.ndarray, conf: np.ndarray, agreement_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Consensus of the views of each keypoint: ``uv: [B, V, K, 2]``, ``conf: [B, V, K]`` (one
    labeling) to ``uv: [B, K, 2]`` and ``conf: [B, K]``.

    The most confident view of a keypoint is its anchor; the views within ``agreement_px`` of
    the anchor (the anchor among them) are averaged, coordinates and confidences. Views that
    disagree, typically one that took a wrong keypoint (a twin, the other corner of an array),
    are left out instead of pulling the average to a plausible point in between, which RANSAC
    could not reject.
    """
    anchor = np.take_along_axis(uv, conf.argmax(axis=1)[:, None, :, None], axis=1)
    agree = np.linalg.norm(uv - anchor, axis=-1) <= agreement_px  # [B, V, K]
    n = agree.sum(axis=1)
    return (
        np.where(agree[..., None], uv, 0.0).sum(axis=1) / n[..., None],
        np.where(agree, conf, 0.0).sum(axis=1) / n,
    )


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
            scales = torch.stack(
                [
                    zoom_parameters(uv_1, w, torch.full((len(x),), fill), self.config.zoom_max)[0]
                    for fill in self.config.zoom_fill
                ]
            )  # [F, B]
            zoom = scales >= self.config.min_zoom
            # Unzoomed views at the single angle 0 would repeat pass 1: skip such images.
            views = zoom.any(dim=0).numpy() | (tuple(self.config.view_angles_deg) != (0.0,))
            if views.any():
                s = torch.where(zoom, scales, torch.ones_like(scales))[:, views]
                uv[views], conf[views] = self._views(x[views], uv_1[views], s)
            uvs.append(uv)
            confs.append(conf)
        return np.concatenate(uvs), np.concatenate(confs)

    def _views(
        self, x: torch.Tensor, uv_1: torch.Tensor, scales: torch.Tensor
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pass 2 on images ``x: [B, 3, S, S]`` around the pass-1 keypoints ``uv_1: [B, K, 2]``
        at the zooms ``scales: [F, B]`` (one row per fill): the views (every zoom at every
        angle) combined per ``config.combine``, ``uv: [B, K, 2]`` and confidences ``[B, K]``."""
        b, size = len(x), x.shape[-1]
        centre = 0.5 * (uv_1.amin(dim=1) + uv_1.amax(dim=1))
        uv_v, conf_v = [], []
        for scale in scales:
            # Centre the box (the zoom's shift at this scale), then rotate about the centre.
            shift = -scale[:, None] * (centre - (size - 1) / 2.0)
            for angle in self.config.view_angles_deg:
                theta = torch.full((b,), math.radians(angle))
                d = torch.einsum("bij,bj->bi", rotation(theta), shift)
                uv, conf = self._run(warp_images(x, theta, scale, d))
                uv_v.append(unmap_points(uv, theta, scale, d, size).numpy())
                conf_v.append(conf.numpy())
        uv_all, conf_all = np.stack(uv_v, axis=1), np.stack(conf_v, axis=1)
        align_labelings(uv_all, conf_all, self.twin)
        if self.config.combine == "median":
            return np.median(uv_all, axis=1), np.median(conf_all, axis=1)
        return combine_views(uv_all, conf_all, self.config.agreement_px)
