"""The small image CNN both mini models share: six camera images in, stride-8 (or 4) features out."""

from __future__ import annotations

import torch
from torch import Tensor, nn

# ImageNet statistics: images arrive in [0, 1] and are standardised inside the model, so image
# noise is bounded in pixel space and the adversary never sees the normalisation.
PIXEL_MEAN = (0.485, 0.456, 0.406)
PIXEL_STD = (0.229, 0.224, 0.225)


def conv_block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    """3x3 conv + GroupNorm + ReLU; GroupNorm keeps train and eval identical (no running stats)."""

    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(8, c_out),
        nn.ReLU(inplace=True),
    )


class ImageBackbone(nn.Module):
    """Per-camera features at 1/``stride`` of the image size, ``dim`` channels.

    Input ``[B, N, 3, H, W]`` with pixels in [0, 1]; output ``[B, N, dim, H/s, W/s]`` (rounded
    up). ``stride=4`` keeps the last downsampling out: on 128 x 72 images a feature pixel then
    spans about 0.8 m at 20 m instead of 1.5 m, what localising and timing a moving agent needs,
    for about 3x the backbone's cost.
    """

    def __init__(self, dim: int = 64, widths: tuple[int, int] = (24, 48), stride: int = 8) -> None:
        super().__init__()
        if stride not in (4, 8):
            raise ValueError(f"ImageBackbone: stride must be 4 or 8, got {stride}")
        self.stride = stride
        self.register_buffer("mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)
        w1, w2 = widths
        self.layers = nn.Sequential(
            conv_block(3, w1, 2),
            conv_block(w1, w2, 2),
            conv_block(w2, dim, 2 if stride == 8 else 1),
            conv_block(dim, dim, 1),
        )

    def forward(self, img: Tensor) -> Tensor:
        if img.dim() != 5 or img.shape[2] != 3:
            raise ValueError(f"batch['img'] must be [B, N, 3, H, W], got {tuple(img.shape)}")
        b, n = img.shape[:2]
        x = (img.flatten(0, 1) - self.mean) / self.std
        feats = self.layers(x)
        return feats.view(b, n, *feats.shape[1:])
