"""Keypoint detection on camera images: full-frame pass, then a zoom-in pass on the target.

Pass 1 runs the network on the whole image and gives coarse keypoints ``uv_1: [B, K, 2]``.
When the target is small (the box of ``uv_1`` is below ``zoom_fill`` of the frame by more than
``min_zoom``), pass 2 warps the image so that this box fills ``zoom_fill`` of the frame at the
centre (scale at most ``zoom_max``; no rotation), runs the network again and maps the keypoints
back with the inverse warp (:func:`perception.augment.unmap_points`). The zoom makes the
heatmaps see a far target at several times its pixel size, which is what keeps the keypoint
error small at long range; the network is trained on both views (:mod:`perception.augment`).

Images are uint8 ``[B, H, W, 3]`` with ``H = W`` equal to the size the network was trained on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from perception.augment import unmap_points, warp_images, zoom_parameters
from perception.network import cells_to_pixels, local_soft_argmax
from perception.options import DetectorConfig
from perception.weights import ModelInfo, load_weights, to_inference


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

    @classmethod
    def from_network(
        cls, net: torch.nn.Module, info: ModelInfo, config: DetectorConfig | None = None
    ) -> KeypointDetector:
        """Wrap an in-memory network (e.g. right after training)."""
        self = cls.__new__(cls)
        self.net, self.info = to_inference(net), info
        self.config = config or DetectorConfig()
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
            uv, conf = self._run(x)
            fill = torch.full((len(x),), self.config.zoom_fill)
            scale, shift = zoom_parameters(uv, w, fill, self.config.zoom_max)
            zoom = scale >= self.config.min_zoom
            if zoom.any():
                theta = torch.zeros(int(zoom.sum()))
                s, d = scale[zoom], shift[zoom]
                uv_z, conf_z = self._run(warp_images(x[zoom], theta, s, d))
                uv[zoom] = unmap_points(uv_z, theta, s, d, w)
                conf[zoom] = conf_z
            uvs.append(uv.numpy())
            confs.append(conf.numpy())
        return np.concatenate(uvs), np.concatenate(confs)
