"""Per-sample randomization: target attitude, the Earth in the background, camera noise.

Each sample has one integer ``seed``; :func:`sample_streams` splits it into independent
generators (attitude, background, noise), so changing one randomizer does not shift the others.
In a dataset the seed comes from ``SeedSequence([root_seed, state_index, sample_index])``
(:func:`sample_seed`), so results do not depend on worker count or work order.

- Attitude: uniform on SO(3) (a normalised 4D Gaussian is uniform on the unit quaternions).
- Earth: with probability ``probability`` a sphere of apparent angular radius in
  ``radius_deg`` is drawn behind the target (only where the target mask is empty), centred at a
  random direction that keeps its limb in or near the frame, with a random spin of a procedural
  ocean / land / cloud texture, lit by the same Sun (Lambert, plus ``ambient``).
- Noise: image intensities ``I`` in ``[0, 1]`` are scaled by an exposure gain drawn uniformly in
  ``exposure``, then get shot noise of variance ``I / full_well`` (the Gaussian approximation of
  ``Poisson(I * full_well) / full_well``) and Gaussian read noise of standard deviation
  ``read_noise`` (fraction of full scale), then are quantized to 8 bits. Defaults: ``full_well = 1000`` electrons (about 8 DN standard deviation at full white)
  and ``read_noise = 0.01`` (about 2.5 DN).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from render.rotations import quaternion_matrix

STREAMS = ("attitude", "background", "noise")


def sample_seed(root_seed: int, state_index: int, sample_index: int) -> int:
    """The integer seed of one sample, from ``SeedSequence([root_seed, state, sample])``."""
    ss = np.random.SeedSequence([root_seed, state_index, sample_index])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))  # fits an int64 column


def sample_streams(seed: int) -> dict[str, np.random.Generator]:
    """Independent generators for each randomizer of the sample with this ``seed``."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {
        name: np.random.default_rng(child) for name, child in zip(STREAMS, children, strict=True)
    }


def random_attitude(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniform on SO(3), as a unit quaternion ``[x, y, z, w]`` with ``w >= 0``."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


@functools.cache
def _earth_texture(height: int = 64, width: int = 128, seed: int = 7) -> np.ndarray:
    """Procedural lat-lon albedo map ``[height, width, 3]`` (fixed seed: the same planet)."""
    rng = np.random.default_rng(seed)
    lat = np.linspace(-np.pi / 2, np.pi / 2, height)[:, None]
    lon = np.linspace(-np.pi, np.pi, width, endpoint=False)[None, :]

    def field(n_terms: int, max_freq: int) -> np.ndarray:
        total = np.zeros((height, width))
        for _ in range(n_terms):
            k_lon, k_lat = rng.integers(1, max_freq + 1, size=2)
            phase = rng.uniform(0, 2 * np.pi, size=2)
            total += np.sin(k_lon * lon + phase[0]) * np.cos(k_lat * lat + phase[1]) / k_lon
        return (total - total.mean()) / total.std()

    land = field(12, 5) > 0.4
    clouds = np.clip(field(16, 9) - 0.3, 0.0, 1.0)
    albedo = np.where(land[..., None], [0.35, 0.33, 0.2], [0.05, 0.15, 0.4])
    return (albedo * (1 - clouds[..., None]) + 0.9 * clouds[..., None]).astype(np.float32)


@dataclass(frozen=True)
class EarthBackground:
    """The Earth as a background sphere; see the module docstring for the distribution."""

    probability: float = 0.5
    radius_deg: tuple[float, float] = (20.0, 70.0)
    ambient: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError("earth.probability must be in [0, 1]")
        lo, hi = self.radius_deg
        if not 0.0 < lo <= hi < 90.0:
            raise ValueError("earth.radius_deg must satisfy 0 < min <= max < 90")

    def draw(
        self,
        image: np.ndarray,
        background: np.ndarray,
        rays_C: np.ndarray,
        s_C: np.ndarray,
        half_diagonal_rad: float,
        rng: np.random.Generator,
    ) -> bool:
        """Add the Earth to ``image: [H, W, 3]`` (float32, in place), weighted by ``background``.

        ``background: [H, W]`` is the uncovered fraction of each pixel (1 for empty space);
        ``rays_C: [3, H, W]`` (float32, one plane per axis) are the unit pixel rays and
        ``s_C: [3]`` the Sun direction, both in the camera frame. Returns whether the Earth is
        present in this sample. Evaluated densely on whole planes (cheaper than gathering the
        pixels of the disc).
        """
        present = rng.random() < self.probability
        alpha = math.radians(rng.uniform(*self.radius_deg))
        theta = rng.uniform(max(0.0, alpha - half_diagonal_rad), alpha + 0.8 * half_diagonal_rad)
        phi = rng.uniform(0.0, 2.0 * math.pi)
        spin = quaternion_matrix(random_attitude(rng))
        if not present:
            return False
        f32 = np.float32
        e = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
        rx, ry, rz = rays_C
        d_e = rx * f32(e[0]) + ry * f32(e[1]) + rz * f32(e[2])
        # Ray t d meets the sphere |x - e| = sin(alpha) at the nearer root; n is its normal.
        t = d_e - np.sqrt(np.maximum(d_e * d_e - f32(math.cos(alpha) ** 2), 0.0))
        inv_r = f32(1.0 / math.sin(alpha))
        n = [(t * r - f32(ek)) * inv_r for r, ek in zip((rx, ry, rz), e, strict=True)]
        # Earth-fixed coordinates of the normal: spin' n.
        body = [
            n[0] * f32(spin[0, j]) + n[1] * f32(spin[1, j]) + n[2] * f32(spin[2, j])
            for j in range(3)
        ]
        tex = _earth_texture()
        th, tw = tex.shape[:2]
        lat = np.arcsin(np.clip(body[2], -1.0, 1.0))
        row = np.rint((lat * f32(1.0 / np.pi) + f32(0.5)) * f32(th - 1)).astype(np.intp)
        lon = np.arctan2(body[1], body[0])
        col = ((lon * f32(0.5 / np.pi) + f32(0.5)) * f32(tw)).astype(np.intp) % tw
        texel = np.take(tex.reshape(-1, 3), row * tw + col, axis=0)
        lambert = n[0] * f32(s_C[0]) + n[1] * f32(s_C[1]) + n[2] * f32(s_C[2])
        weight = (
            background * (d_e > math.cos(alpha)) * (f32(self.ambient) + np.maximum(lambert, 0.0))
        )
        image += texel * weight[..., None]
        return True


@dataclass(frozen=True)
class CameraNoise:
    """Exposure gain, shot noise and read noise; see the module docstring for the levels."""

    full_well: float = 1000.0
    read_noise: float = 0.01
    exposure: tuple[float, float] = (0.9, 1.1)

    def __post_init__(self) -> None:
        if not self.full_well > 0:
            raise ValueError("noise.full_well must be positive")
        if not self.read_noise >= 0:
            raise ValueError("noise.read_noise must be non-negative")
        if not 0 < self.exposure[0] <= self.exposure[1]:
            raise ValueError("noise.exposure must satisfy 0 < min <= max")

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy 8-bit image ``[H, W, 3]`` from intensities ``image: [H, W, 3]`` in [0, 1].

        Shot noise uses the Gaussian approximation of the Poisson law (variance
        ``I / full_well``), summed with the read noise: ``I + sqrt(I / full_well +
        read_noise^2) z``. The standard normal ``z`` is drawn by inverse-CDF lookup of uniform
        16-bit integers (65536 equiprobable quantiles, tails cut at 4.2 sigma), three times
        cheaper than float sampling and indistinguishable after 8-bit quantization.
        """
        gain = rng.uniform(*self.exposure)
        signal = np.clip(np.asarray(image, dtype=np.float32) * np.float32(gain), 0.0, 1.0)
        sigma = np.sqrt(signal * np.float32(1.0 / self.full_well) + np.float32(self.read_noise**2))
        z = _normal_quantiles()[rng.integers(0, 1 << 16, size=signal.shape, dtype=np.uint16)]
        signal += sigma * z
        signal *= np.float32(255.0)
        return np.clip(np.rint(signal), 0, 255).astype(np.uint8)


@functools.cache
def _normal_quantiles() -> np.ndarray:
    """The 65536 mid-quantiles of N(0, 1), ``[65536]`` float32."""
    from scipy.special import ndtri  # here, once: importing scipy.special costs ~0.2 s

    return ndtri((np.arange(1 << 16) + 0.5) / (1 << 16)).astype(np.float32)
