"""Label-preserving augmentations for keypoint training, on whole batches, from a seeded generator.

Geometric: a similarity transform of the image plane about the image centre ``c`` (in-plane
rotation ``theta``, scale ``s``, shift ``d``), applied to the pixels with ``grid_sample`` and to
the keypoint labels with the same map,

    ``uv' = s R(theta) (uv - c) + c + d``;

keypoints moved out of the frame become invisible. A rotation about the optical axis is a camera
roll, so the rotated image is a valid view of the same scene; scale changes and shifts
approximate a different range and pointing. Two modes are drawn per image:

- *full frame* (probability ``1 - zoom_probability``): ``s`` near 1 and a small shift;
- *zoom-in*: the crop that the detector's second pass uses (:mod:`perception.detector`): the
  box of the true keypoints, its centre jittered by up to ``zoom_jitter`` of its size, is scaled
  to fill ``zoom_fill`` of the frame (``s`` at most ``zoom_max``) and moved to the centre.

No mirror flips (they change the target's handedness, so the keypoint labels would be wrong).
Photometric: exposure gain, gamma and additive Gaussian read noise; these leave labels unchanged.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn import functional as F

from perception.options import AugmentConfig


def _uniform(gen: torch.Generator, n: int, lo: float, hi: float) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=gen)


def rotation(theta: Tensor) -> Tensor:
    """In-plane rotation matrices ``[B, 2, 2]`` of angles ``theta: [B]`` (radians)."""
    cos, sin = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)


def map_points(uv: Tensor, theta: Tensor, scale: Tensor, shift: Tensor, size: int) -> Tensor:
    """``uv' = s R(theta) (uv - c) + c + d`` for ``uv: [B, K, 2]``, per-image ``theta, s: [B]``,
    ``d: [B, 2]``, on a square image of side ``size``."""
    c = (size - 1) / 2.0
    return scale[:, None, None] * torch.einsum("bij,bkj->bki", rotation(theta), uv - c) + (
        c + shift[:, None, :]
    )


def unmap_points(uv: Tensor, theta: Tensor, scale: Tensor, shift: Tensor, size: int) -> Tensor:
    """Inverse of :func:`map_points`: ``uv = R(theta)' (uv' - c - d) / s + c``."""
    c = (size - 1) / 2.0
    local = (uv - c - shift[:, None, :]) / scale[:, None, None]
    return torch.einsum("bji,bkj->bki", rotation(theta), local) + c


def warp_images(images: Tensor, theta: Tensor, scale: Tensor, shift: Tensor) -> Tensor:
    """Resample square images ``[B, C, S, S]`` under the map of :func:`map_points` (bilinear,
    zeros outside). In normalised coordinates ``n = (2 / S) (u - c)`` the output-to-input map is
    ``n_in = R' (n_out - 2 d / S) / s``."""
    b, ch, h, w = images.shape
    if h != w:
        raise ValueError(f"images must be square, got {h} x {w}")
    Rt = rotation(theta).transpose(1, 2) / scale[:, None, None]
    t = -(Rt @ (2.0 * shift[:, :, None] / w))
    grid = F.affine_grid(torch.cat([Rt, t], dim=2), [b, ch, h, w], align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def zoom_parameters(uv: Tensor, size: int, fill: Tensor, max_scale: float) -> tuple[Tensor, Tensor]:
    """Scale ``[B]`` and shift ``[B, 2]`` that move the box of ``uv: [B, K, 2]`` to the image
    centre and scale its larger side to ``fill * size`` (scale clipped to ``[1, max_scale]``)."""
    lo, hi = uv.amin(dim=1), uv.amax(dim=1)
    extent = (hi - lo).amax(dim=1).clamp_min(1.0)
    scale = (fill * size / extent).clamp(1.0, max_scale)
    centre = 0.5 * (lo + hi)
    shift = -scale[:, None] * (centre - (size - 1) / 2.0)
    return scale, shift


def augment_batch(
    images: Tensor, uv: Tensor, visible: Tensor, config: AugmentConfig, gen: torch.Generator
) -> tuple[Tensor, Tensor, Tensor]:
    """Augment a batch.

    Parameters
    ----------
    images
        ``[B, 3, S, S]`` floats in 0..1.
    uv
        Keypoint pixel coordinates ``[B, K, 2]`` (OpenCV convention; out-of-frame ones too).
    visible
        ``[B, K]`` booleans.
    config
        Augmentation ranges.
    gen
        Seeded generator; the same generator state gives the same augmentation.

    Returns
    -------
    images, uv, visible
        Augmented copies with the same shapes.
    """
    b, _, size, _ = images.shape
    theta = _uniform(gen, b, -1.0, 1.0) * math.radians(config.rotate_deg)
    scale = _uniform(gen, b, *config.scale)
    shift = (torch.rand(b, 2, generator=gen) * 2 - 1) * config.shift_px
    zoom = torch.rand(b, generator=gen) < config.zoom_probability
    fill = _uniform(gen, b, *config.zoom_fill)
    lo, hi = uv.amin(dim=1), uv.amax(dim=1)
    jitter = (torch.rand(b, 2, generator=gen) * 2 - 1) * config.zoom_jitter
    jittered = uv + (jitter * (hi - lo).amax(dim=1, keepdim=True))[:, None, :]
    z_scale, z_shift = zoom_parameters(jittered, size, fill, config.zoom_max)
    scale = torch.where(zoom, z_scale, scale)
    # The zoom shift centres the box before rotation; rotating about the centre keeps it there.
    shift = torch.where(zoom[:, None], torch.einsum("bij,bj->bi", rotation(theta), z_shift), shift)
    uv_out = map_points(uv, theta, scale, shift, size)
    out = warp_images(images, theta, scale, shift)
    inside = ((uv_out >= -0.5) & (uv_out <= size - 0.5)).all(dim=-1)
    gain = _uniform(gen, b, *config.gain)[:, None, None, None]
    gamma = _uniform(gen, b, *config.gamma)[:, None, None, None]
    sigma = _uniform(gen, b, *config.noise_std)[:, None, None, None]
    noise = torch.randn(out.shape, generator=gen) * sigma
    out = ((out.clamp(0, 1) ** gamma) * gain + noise).clamp(0, 1)
    return out, uv_out, visible & inside
