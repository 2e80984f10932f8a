"""Geometric lifting of camera features onto the BEV grid, shared by both mini models.

Each BEV cell is a pillar of a few 3D points (heights in the lidar frame). Every point is
projected into every camera with ``lidar2img``; where it lands in front of the camera and inside
the image, the camera's feature map is bilinearly sampled there. Features are averaged over the
cameras that see a point, kept per height, then fused by a small conv stack plus a learned BEV
positional embedding. No learned flatten: a feature moves in BEV exactly as the geometry says.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import BEVGrid

# LIDAR_TOP is about 1.84 m above the ground: these pillars sample ground, body and roof height.
DEFAULT_HEIGHTS: tuple[float, ...] = (-1.0, 0.5, 2.0)


def bev_cell_centres(grid: BEVGrid, size: tuple[int, int]) -> Tensor:
    """``[rows, cols, 2]`` (x, y) centres of a ``size`` raster over ``grid`` (spec's indexing)."""

    rows, cols = size
    dx = (grid.x_max - grid.x_min) / cols
    dy = (grid.y_max - grid.y_min) / rows
    xs = grid.x_min + (torch.arange(cols, dtype=torch.float32) + 0.5) * dx
    ys = grid.y_min + (torch.arange(rows, dtype=torch.float32) + 0.5) * dy
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx, yy], dim=-1)


def project_points(points: Tensor, lidar2img: Tensor, eps: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Pixels ``[B, N, P, 2]`` and depth ``[B, N, P]`` of lidar-frame ``points [P, 3]``."""

    homo = torch.cat([points, torch.ones_like(points[:, :1])], dim=-1)  # [P, 4]
    cam = torch.einsum("bnij,pj->bnpi", lidar2img, homo)
    depth = cam[..., 2]
    uv = cam[..., :2] / depth.clamp(min=eps).unsqueeze(-1)
    return uv, depth


def lift_features(
    feats: Tensor,
    lidar2img: Tensor,
    points: Tensor,
    image_size: tuple[int, int],
    min_depth: float = 0.1,
) -> Tensor:
    """Average of the camera features seen at each point: ``[B, C, P]``.

    ``feats [B, N, C, h, w]`` are feature maps of images of ``image_size = (H, W)`` pixels;
    ``lidar2img`` maps to those pixels. A point seen by no camera gets zeros.
    """

    b, n, c = feats.shape[:3]
    height, width = image_size
    uv, depth = project_points(points, lidar2img.to(feats.dtype))
    # pixel centres at integer coordinates -> grid_sample's align_corners=False normalisation
    norm = torch.stack([(2 * uv[..., 0] + 1) / width - 1, (2 * uv[..., 1] + 1) / height - 1], -1)
    valid = (depth > min_depth) & (norm.abs() <= 1).all(dim=-1)  # [B, N, P]
    norm = torch.where(valid.unsqueeze(-1), norm, torch.full_like(norm, 2.0))
    sampled = F.grid_sample(
        feats.flatten(0, 1),
        norm.flatten(0, 1).unsqueeze(2),  # [B*N, P, 1, 2]
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    ).view(b, n, c, -1)
    weight = valid.to(feats.dtype).unsqueeze(2)  # [B, N, 1, P]
    return (sampled * weight).sum(1) / weight.sum(1).clamp(min=1.0)


class BEVEncoder(nn.Module):
    """Camera features -> BEV features ``[B, dim, rows, cols]`` over the lidar-frame grid.

    ``size`` is the BEV feature raster (coarser than the target grid; dense heads upsample).
    """

    def __init__(
        self,
        grid: BEVGrid,
        dim: int = 64,
        size: tuple[int, int] = (32, 32),
        heights: tuple[float, ...] = DEFAULT_HEIGHTS,
    ) -> None:
        super().__init__()
        if not heights:
            raise ValueError("BEVEncoder needs at least one pillar height")
        self.size = size
        centres = bev_cell_centres(grid, size).flatten(0, 1)  # [R*C, 2]
        pts = [torch.cat([centres, torch.full_like(centres[:, :1], z)], -1) for z in heights]
        self.register_buffer("points", torch.cat(pts, 0), persistent=False)  # [Z*R*C, 3]
        self.num_heights = len(heights)
        self.fuse = nn.Sequential(
            nn.Conv2d(dim * len(heights), dim, 1, bias=False),
            nn.GroupNorm(8, dim),
            nn.ReLU(inplace=True),
            nn.Conv2d(dim, dim, 3, padding=1, bias=False),
            nn.GroupNorm(8, dim),
            nn.ReLU(inplace=True),
            nn.Conv2d(dim, dim, 3, padding=1),
        )
        self.pos = nn.Parameter(torch.randn(1, dim, *size) * 0.02)

    def forward(self, feats: Tensor, lidar2img: Tensor, image_size: tuple[int, int]) -> Tensor:
        if lidar2img.shape != (*feats.shape[:2], 4, 4):
            raise ValueError(
                f"batch['lidar2img'] must be [B, N, 4, 4] matching the images, "
                f"got {tuple(lidar2img.shape)} for features {tuple(feats.shape)}"
            )
        b, _, c = feats.shape[:3]
        rows, cols = self.size
        lifted = lift_features(feats, lidar2img, self.points, image_size)  # [B, C, Z*R*C]
        lifted = lifted.view(b, c, self.num_heights, rows, cols).flatten(1, 2)
        return self.fuse(lifted) + self.pos
