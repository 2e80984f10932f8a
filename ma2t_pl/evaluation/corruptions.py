"""Natural corruptions of the camera images in torch: batched, on the images' device, seeded.

Six corruptions of ImageNet-C (Hendrycks & Dietterich 2019) at its five severities, applied to
every camera image (any leading dimensions, ``[..., 3, H, W]``, pixels in [0, 1]); outputs are
clipped to [0, 1]. The per-severity parameters are ImageNet-C's. Spatial parameters (blur radii,
zoom) are ImageNet-C's pixel values at 224 x 224, scaled by ``min(H, W) / 224``.

- ``gaussian_noise``: ``x + N(0, c^2)``; ``shot_noise``: ``Poisson(c x) / c``;
- ``contrast``: ``(x - mean) c + mean``, the mean over each image's pixels and channels;
- ``snow``: ImageNet-C's procedure: a Gaussian snow layer, zoomed, thresholded, motion-blurred
  along a random angle in [-135, -45] degrees (a one-sided Gaussian-weighted line kernel, as
  ImageMagick's motion blur), the image brightened towards ``1.5 gray + 0.5``, then the layer and
  its 180-degree rotation added;
- ``frost``: ``c0 x + c1 frost``. ImageNet-C crops photographs of frost; no image files ship
  here, so the frost is procedural and fixed by the seed: fractal value noise (5 octaves,
  persistence 0.5) for the hazy ice sheet plus needle crystals (sparse seeds drawn out by
  line kernels at two random angles), tinted blue-white. Its mean brightness is about that of
  ImageNet-C's frost photographs (0.45);
- ``spatter``: ImageNet-C's liquid layer (Gaussian, blurred, thresholded). Severities 1-3 are
  water: the layer, normalised to its maximum and scaled by the intensity, adds a pale cyan
  (ImageNet-C additionally shades drop rims by a Canny/distance-transform step, left out here).
  Severities 4-5 are mud, as ImageNet-C: the blurred drop mask above 0.8 replaces the pixels by
  brown.

:func:`corrupt` is the functional form; :class:`CorruptImages` corrupts the ``img`` of a batch
dict, seeding every sample from ``(seed, scene_index, frame_index)`` so a sample's corruption
does not depend on how it was batched.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ma2t_pl.randomness import SCENE_FACTOR, generator, mix_seed

SEVERITIES = (1, 2, 3, 4, 5)
GAUSSIAN_NOISE = (0.08, 0.12, 0.18, 0.26, 0.38)
SHOT_NOISE = (60.0, 25.0, 12.0, 5.0, 3.0)
CONTRAST = (0.4, 0.3, 0.2, 0.1, 0.05)
FROST = ((1.0, 0.4), (0.8, 0.6), (0.7, 0.7), (0.65, 0.7), (0.6, 0.75))
# loc, scale, zoom, threshold, blur radius, blur sigma, blend
SNOW = (
    (0.1, 0.3, 3.0, 0.5, 10, 4, 0.8),
    (0.2, 0.3, 2.0, 0.5, 12, 4, 0.7),
    (0.55, 0.3, 4.0, 0.9, 12, 8, 0.7),
    (0.55, 0.3, 4.5, 0.85, 12, 8, 0.65),
    (0.55, 0.3, 2.5, 0.85, 12, 12, 0.55),
)
# loc, scale, sigma, threshold, intensity (water) or mud blur sigma, mud?
SPATTER = (
    (0.65, 0.3, 4, 0.69, 0.6, False),
    (0.65, 0.3, 3, 0.68, 0.6, False),
    (0.65, 0.3, 2, 0.68, 0.5, False),
    (0.65, 0.3, 1, 0.65, 1.5, True),
    (0.67, 0.4, 1, 0.65, 1.5, True),
)
WATER_COLOUR = (175 / 255, 238 / 255, 238 / 255)
MUD_COLOUR = (63 / 255, 42 / 255, 20 / 255)
FROST_TINT = (0.86, 0.93, 1.0)
GRAY = (0.299, 0.587, 0.114)
IMAGENET_C_SIZE = 224


def _scale(h: int, w: int) -> float:
    return min(h, w) / IMAGENET_C_SIZE


def _colour(values: tuple[float, ...], like: Tensor) -> Tensor:
    return torch.tensor(values, dtype=like.dtype, device=like.device).reshape(1, 3, 1, 1)


def _gaussian_blur(x: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of ``[M, C, H, W]`` with reflect padding."""
    if sigma <= 0:
        return x
    radius = max(1, math.ceil(3 * sigma))
    radius = min(radius, x.shape[-2] - 1, x.shape[-1] - 1)
    t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    c = x.shape[1]
    x = F.conv2d(
        F.pad(x, (radius, radius, 0, 0), mode="reflect"),
        k.view(1, 1, 1, -1).expand(c, 1, 1, -1),
        groups=c,
    )
    return F.conv2d(
        F.pad(x, (0, 0, radius, radius), mode="reflect"),
        k.view(1, 1, -1, 1).expand(c, 1, -1, 1),
        groups=c,
    )


def _motion_blur(x: Tensor, radius: float, sigma: float, angles: Tensor) -> Tensor:
    """One-sided line blur of single-channel ``[M, 1, H, W]``, one angle (degrees) per image."""
    r = max(1, round(radius))
    size = 2 * r + 1
    t = torch.arange(0, r + 1, dtype=x.dtype, device=x.device)
    weights = torch.exp(-0.5 * (t / max(sigma, 1e-6)) ** 2)
    rad = torch.deg2rad(angles).to(x.dtype)[:, None]
    col = (r + t * torch.cos(rad)).round().long()
    row = (r - t * torch.sin(rad)).round().long()
    kernel = torch.zeros(x.shape[0], size * size, dtype=x.dtype, device=x.device)
    kernel.scatter_add_(1, row * size + col, weights.expand_as(row).contiguous())
    kernel = (kernel / kernel.sum(1, keepdim=True)).view(-1, 1, size, size)
    m = x.shape[0]
    padded = F.pad(x.view(1, m, *x.shape[-2:]), (r, r, r, r), mode="replicate")
    return F.conv2d(padded, kernel, groups=m).view_as(x)


def _zoom(x: Tensor, factor: float) -> Tensor:
    """ImageNet-C's clipped zoom: the central ``1 / factor`` crop resized back to full size."""
    h, w = x.shape[-2:]
    ch, cw = max(1, round(h / factor)), max(1, round(w / factor))
    top, left = (h - ch) // 2, (w - cw) // 2
    crop = x[..., top : top + ch, left : left + cw]
    return F.interpolate(crop, size=(h, w), mode="bilinear", align_corners=False)


def _gray(x: Tensor) -> Tensor:
    return (x * _colour(GRAY, x)).sum(1, keepdim=True)


def gaussian_noise(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    c = GAUSSIAN_NOISE[severity - 1]
    noise = torch.randn(x.shape, generator=gen, device=x.device, dtype=x.dtype)
    return x + c * noise


def shot_noise(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    c = SHOT_NOISE[severity - 1]
    return torch.poisson(x.clamp(min=0) * c, generator=gen) / c


def contrast(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    c = CONTRAST[severity - 1]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    return (x - mean) * c + mean


def frost_texture(m: int, h: int, w: int, gen: torch.Generator, like: Tensor) -> Tensor:
    """``m`` procedural frost images ``[m, 3, h, w]`` in [0, 1] (see the module docstring)."""
    opts = {"generator": gen, "device": like.device, "dtype": like.dtype}
    haze = torch.zeros(m, 1, h, w, device=like.device, dtype=like.dtype)
    for octave in range(5):
        cells = 2 ** (octave + 2)
        grid = torch.rand(m, 1, cells, max(2, round(cells * w / h)), **opts)
        haze += 0.5**octave * F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)
    low = haze.amin(dim=(2, 3), keepdim=True)
    high = haze.amax(dim=(2, 3), keepdim=True)
    haze = (haze - low) / (high - low).clamp(min=1e-6)
    crystals = torch.zeros_like(haze)
    length = max(2.0, 0.12 * min(h, w))
    for _ in range(2):
        seeds = (torch.rand(m, 1, h, w, **opts) < 0.02).to(like.dtype)
        angles = torch.rand(m, **opts) * 360
        crystals += _motion_blur(seeds, length, length / 2, angles)
    crystals = (crystals / crystals.amax(dim=(2, 3), keepdim=True).clamp(min=1e-6)).sqrt()
    frost = (0.1 + 0.45 * haze**1.5 + 0.6 * crystals).clamp(0, 1)
    return frost * _colour(FROST_TINT, like)


def frost(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    c0, c1 = FROST[severity - 1]
    return c0 * x + c1 * frost_texture(x.shape[0], x.shape[-2], x.shape[-1], gen, x)


def snow(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    loc, scale, zoom, threshold, radius, sigma, blend = SNOW[severity - 1]
    m, _, h, w = x.shape
    s = _scale(h, w)
    opts = {"generator": gen, "device": x.device, "dtype": x.dtype}
    layer = loc + scale * torch.randn(m, 1, h, w, **opts)
    layer = _zoom(layer, zoom)
    layer = torch.where(layer < threshold, torch.zeros_like(layer), layer)
    angles = torch.rand(m, **opts) * 90 - 135
    layer = _motion_blur(layer, radius * s, sigma * s, angles)
    x = blend * x + (1 - blend) * torch.maximum(x, _gray(x) * 1.5 + 0.5)
    return x + layer + layer.flip(-1, -2)


def spatter(x: Tensor, severity: int, gen: torch.Generator) -> Tensor:
    loc, scale, sigma, threshold, intensity, mud = SPATTER[severity - 1]
    m, _, h, w = x.shape
    s = _scale(h, w)
    liquid = loc + scale * torch.randn(m, 1, h, w, generator=gen, device=x.device, dtype=x.dtype)
    liquid = _gaussian_blur(liquid, sigma * s)
    liquid = torch.where(liquid < threshold, torch.zeros_like(liquid), liquid)
    if not mud:
        peak = liquid.amax(dim=(2, 3), keepdim=True).clamp(min=1e-6)
        return x + liquid / peak * intensity * _colour(WATER_COLOUR, x)
    mask = _gaussian_blur((liquid > threshold).to(x.dtype), intensity * s)
    mask = torch.where(mask < 0.8, torch.zeros_like(mask), mask)
    return x * (1 - mask) + _colour(MUD_COLOUR, x) * mask


Corruption = Callable[[Tensor, int, torch.Generator], Tensor]
CORRUPTIONS: dict[str, Corruption] = {
    "contrast": contrast,
    "frost": frost,
    "snow": snow,
    "gaussian_noise": gaussian_noise,
    "shot_noise": shot_noise,
    "spatter": spatter,
}


def corrupt(img: Tensor, name: str, severity: int, seed: int = 0) -> Tensor:
    """Corruption ``name`` at ``severity`` (1-5) of images ``[..., 3, H, W]`` in [0, 1]."""
    if name not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {name!r}; known: {', '.join(CORRUPTIONS)}")
    if severity not in SEVERITIES:
        raise ValueError(f"corruption severity must be one of 1-5, got {severity!r}")
    if img.dim() < 3 or img.shape[-3] != 3:
        raise ValueError(f"corrupt expects images [..., 3, H, W], got shape {tuple(img.shape)}")
    flat = img.reshape(-1, *img.shape[-3:])
    out = CORRUPTIONS[name](flat, severity, generator(seed, img.device))
    return out.clamp(0.0, 1.0).reshape(img.shape)


@dataclass(frozen=True)
class CorruptImages:
    """A batch transform: ``batch -> batch`` with ``img`` corrupted, other entries shared."""

    name: str
    severity: int
    seed: int = 0

    def __post_init__(self) -> None:
        if self.name not in CORRUPTIONS:
            raise ValueError(f"unknown corruption {self.name!r}; known: {', '.join(CORRUPTIONS)}")
        if self.severity not in SEVERITIES:
            raise ValueError(f"corruption severity must be one of 1-5, got {self.severity!r}")

    def sample_seed(self, batch: Mapping[str, Any], index: int) -> int:
        """``(seed, scene_index, frame_index)`` mixed into one seed (index if they are absent)."""
        scene = int(batch["scene_index"][index]) if "scene_index" in batch else 0
        frame = int(batch["frame_index"][index]) if "frame_index" in batch else index
        return mix_seed(self.seed, scene, frame, outer_factor=SCENE_FACTOR, bits=63)

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        img = batch["img"]
        out = [
            corrupt(img[i], self.name, self.severity, self.sample_seed(batch, i))
            for i in range(img.shape[0])
        ]
        return {**batch, "img": torch.stack(out)}
