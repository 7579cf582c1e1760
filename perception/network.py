"""Keypoint CNN: a strided encoder, a light decoder, heatmaps and a differentiable decoder.

The network maps an image ``I: [B, 3, H, W]`` (float, 0..1) to, for each of ``K`` keypoints,

- a heatmap of logits ``Hm: [B, K, H/4, W/4]`` (one quarter of the input resolution),
- sub-pixel image coordinates ``uv: [B, K, 2]`` decoded by a spatial softmax followed by the
  expectation of the pixel grid (soft-argmax / DSNT, Nibali et al. 2018), which is
  differentiable, so the coordinate loss trains the heatmaps directly,
- a confidence logit ``c: [B, K]`` (trained against the ground-truth visibility), whose sigmoid
  says whether the keypoint is visible and localised; PnP uses only confident keypoints.

Pixel convention (OpenCV): the centre of the top-left pixel is ``(0, 0)``; ``u`` grows to the
right, ``v`` downwards. Heatmap cell ``j`` covers input pixels ``[4 j - 0.5, 4 j + 3.5]``, so its
centre is at pixel ``4 j + 1.5``.

Sized for CPU inference: four stride-2 stages (16-96 channels) and a two-step decoder with skip
connections back to 32 x 32 heatmaps at 128 x 128 input (about 0.34 M parameters).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

ARCHITECTURE = "keypoint-cnn-v1"
STRIDE = 4


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    """3 x 3 convolution, batch norm, ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def soft_argmax(heatmaps: Tensor) -> tuple[Tensor, Tensor]:
    """Spatial softmax and expected coordinates of heatmap logits (DSNT decoding).

    Parameters
    ----------
    heatmaps
        Logits ``[B, K, h, w]``.

    Returns
    -------
    uv
        Expected coordinates in heatmap cells ``[B, K, 2]`` (``u`` = column, ``v`` = row;
        cell centres at integers).
    prob
        The normalised heatmaps ``[B, K, h, w]`` (each sums to 1).
    """
    b, k, h, w = heatmaps.shape
    prob = F.softmax(heatmaps.reshape(b, k, h * w), dim=-1).reshape(b, k, h, w)
    cols = torch.arange(w, dtype=prob.dtype, device=prob.device)
    rows = torch.arange(h, dtype=prob.dtype, device=prob.device)
    u = (prob.sum(dim=2) * cols).sum(dim=-1)
    v = (prob.sum(dim=3) * rows).sum(dim=-1)
    return torch.stack([u, v], dim=-1), prob


def peak_window(heatmaps: Tensor, radius: int) -> Tensor:
    """Boolean mask ``[B, K, h, w]`` of the ``(2 radius + 1)^2`` cells around each peak."""
    b, k, h, w = heatmaps.shape
    peak = heatmaps.reshape(b, k, h * w).argmax(dim=-1)
    pu, pv = (peak % w)[..., None, None], (peak // w)[..., None, None]
    cols = torch.arange(w, device=heatmaps.device).view(1, 1, 1, w)
    rows = torch.arange(h, device=heatmaps.device).view(1, 1, h, 1)
    return ((cols - pu).abs() <= radius) & ((rows - pv).abs() <= radius)


def local_soft_argmax(heatmaps: Tensor, radius: int) -> Tensor:
    """Soft-argmax restricted to a ``(2 radius + 1)^2`` window around each heatmap's peak.

    With a multimodal heatmap (a keypoint the network cannot tell from a symmetric twin) the
    global expectation falls between the modes; the local one stays on the strongest mode, so
    a wrong identity becomes a clean outlier for RANSAC instead of a point in between.

    Parameters
    ----------
    heatmaps
        Logits ``[B, K, h, w]``.
    radius
        Half-width of the window in cells.

    Returns
    -------
    Tensor
        Coordinates in heatmap cells ``[B, K, 2]``.
    """
    masked = heatmaps.masked_fill(~peak_window(heatmaps, radius), float("-inf"))
    return soft_argmax(masked)[0]


def peak_mass(prob: Tensor, radius: int) -> Tensor:
    """Probability mass of normalised heatmaps ``prob: [B, K, h, w]`` within ``radius`` cells of
    each peak, ``[B, K]`` in 0..1: near 1 for a sharp single peak, small for a diffuse or
    multimodal heatmap (a keypoint that is dark, hidden or ambiguous)."""
    return (prob * peak_window(prob, radius)).sum(dim=(2, 3))


def cells_to_pixels(uv_cells: Tensor) -> Tensor:
    """Heatmap-cell coordinates to input-pixel coordinates (OpenCV convention), ``[..., 2]``."""
    return uv_cells * STRIDE + (STRIDE - 1) / 2.0


def pixels_to_cells(uv_px: Tensor) -> Tensor:
    """Input-pixel coordinates to heatmap-cell coordinates, the inverse of ``cells_to_pixels``."""
    return (uv_px - (STRIDE - 1) / 2.0) / STRIDE


class KeypointNet(nn.Module):
    """Strided encoder + light decoder to quarter-resolution heatmaps, with confidences.

    Parameters
    ----------
    n_keypoints
        Number of keypoints ``K`` (one heatmap and one confidence each).
    width
        Channel widths of the encoder stages ``(stem, s1, s2, s3)``.
    """

    def __init__(self, n_keypoints: int, width: tuple[int, int, int, int] = (16, 32, 64, 96)):
        super().__init__()
        c0, c1, c2, c3 = width
        self.n_keypoints = n_keypoints
        self.width = tuple(width)
        self.stem = _conv(3, c0, stride=2)  # H/2
        self.stage1 = nn.Sequential(_conv(c0, c1, stride=2), _conv(c1, c1))  # H/4
        self.stage2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))  # H/8
        self.stage3 = nn.Sequential(_conv(c2, c3, stride=2), _conv(c3, c3))  # H/16
        self.up2 = _conv(c3 + c2, c2)
        self.up1 = _conv(c2 + c1, 48)
        self.head = nn.Conv2d(48, n_keypoints, 1)
        self.confidence = nn.Linear(2 * c3 + n_keypoints, n_keypoints)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """Run the network.

        Parameters
        ----------
        images
            ``[B, 3, H, W]`` floats in 0..1, ``H`` and ``W`` multiples of 16.

        Returns
        -------
        dict
            ``heatmaps [B, K, H/4, W/4]`` logits, ``prob`` (normalised heatmaps), ``uv [B, K, 2]``
            pixel coordinates, ``confidence_logit [B, K]``.
        """
        s1 = self.stage1(self.stem(images))
        s2 = self.stage2(s1)
        s3 = self.stage3(s2)
        d2 = self.up2(torch.cat([F.interpolate(s3, size=s2.shape[-2:], mode="nearest"), s2], 1))
        d1 = self.up1(torch.cat([F.interpolate(d2, size=s1.shape[-2:], mode="nearest"), s1], 1))
        heatmaps = self.head(d1)
        uv_cells, prob = soft_argmax(heatmaps)
        pooled = torch.cat(
            [s3.mean(dim=(2, 3)), s3.amax(dim=(2, 3)), heatmaps.amax(dim=(2, 3))], dim=1
        )
        return {
            "heatmaps": heatmaps,
            "prob": prob,
            "uv": cells_to_pixels(uv_cells),
            "confidence_logit": self.confidence(pooled),
        }


def build_network(architecture: str, n_keypoints: int) -> KeypointNet:
    """Instantiate the network named ``architecture``; raise ``ValueError`` for an unknown name."""
    if architecture != ARCHITECTURE:
        raise ValueError(f"unknown network architecture {architecture!r} (known: {ARCHITECTURE})")
    return KeypointNet(n_keypoints)
