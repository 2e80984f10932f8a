"""Geometric lifting of camera features onto the BEV grid, shared by both mini models.

Each BEV cell is a pillar of a few 3D points (heights in the lidar frame). Every point is
projected into every camera with ``lidar2img``; where it lands in front of the camera and inside
the image, the camera's feature map is bilinearly sampled there. Features are averaged over the
cameras that see a point, kept per height, then fused by a small conv stack plus a learned BEV
positional embedding. No learned flatten: a feature moves in BEV exactly as the geometry says.

Temporal models (``history=T``) add the previous ``T`` keyframes' BEV, computed without
gradients (:class:`HistoryBEV`) and aligned by ego motion (:class:`TemporalFusion`, as
BEVFormer's temporal self-attention is fed): a single frame shows where an agent is, several
show how fast it moves.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import BEVGrid

# LIDAR_TOP is about 1.84 m above the ground: these pillars sample ground, body and roof height.
DEFAULT_HEIGHTS: tuple[float, ...] = (-1.0, 0.5, 2.0)


def bev_cell_size(grid: BEVGrid, size: tuple[int, int]) -> tuple[float, float]:
    """``(dx, dy)`` in metres of one cell of a ``size = (rows, cols)`` raster over ``grid``."""
    rows, cols = size
    return (grid.x_max - grid.x_min) / cols, (grid.y_max - grid.y_min) / rows


def bev_cell_centres(grid: BEVGrid, size: tuple[int, int]) -> Tensor:
    """``[rows, cols, 2]`` (x, y) centres of a ``size`` raster over ``grid`` (spec's indexing)."""

    rows, cols = size
    dx, dy = bev_cell_size(grid, size)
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

    Bilinear sampling as ``grid_sample(align_corners=False, padding_mode="zeros")`` does it, but
    only for the (sample, camera, point) triples that see the point (about one camera in six),
    as row gathers from channels-last features: forward and backward cost scale with the seen
    points, and the backward is a row-wise ``index_add`` instead of a per-channel scatter.
    """

    b, n, c, h, w = feats.shape
    num_points = points.shape[0]
    height, width = image_size
    uv, depth = project_points(points, lidar2img.to(feats.dtype))
    # pixel centres at integer coordinates -> grid_sample's align_corners=False normalisation
    norm = torch.stack([(2 * uv[..., 0] + 1) / width - 1, (2 * uv[..., 1] + 1) / height - 1], -1)
    valid = (depth > min_depth) & (norm.abs() <= 1).all(dim=-1)  # [B, N, P]
    # grid_sample samples in float32 under autocast: so does this
    low = feats.dtype in (torch.float16, torch.bfloat16)
    dtype = torch.float32 if low and torch.is_autocast_enabled(feats.device.type) else feats.dtype
    bi, ni, pi = valid.nonzero(as_tuple=True)
    seen = norm[bi, ni, pi].to(dtype)  # [V, 2]
    ix = ((seen[:, 0] + 1) * w - 1) / 2  # feature-map pixel coordinates, as grid_sample's
    iy = ((seen[:, 1] + 1) * h - 1) / 2
    x0, y0 = ix.floor(), iy.floor()
    table = feats.to(dtype).permute(0, 1, 3, 4, 2).reshape(b * n * h * w, c)
    base = (bi * n + ni) * (h * w)
    sampled = feats.new_zeros((), dtype=dtype)
    for xc, yc, weight in (
        (x0, y0, (x0 + 1 - ix) * (y0 + 1 - iy)),
        (x0 + 1, y0, (ix - x0) * (y0 + 1 - iy)),
        (x0, y0 + 1, (x0 + 1 - ix) * (iy - y0)),
        (x0 + 1, y0 + 1, (ix - x0) * (iy - y0)),
    ):
        inside = (xc >= 0) & (xc < w) & (yc >= 0) & (yc < h)  # zero padding outside
        row = base + (yc.clamp(0, h - 1) * w + xc.clamp(0, w - 1)).long()
        sampled = sampled + table.index_select(0, row) * (weight * inside).unsqueeze(-1)
    total = table.new_zeros(b * num_points, c).index_add_(0, bi * num_points + pi, sampled)
    count = valid.sum(1).clamp(min=1).to(dtype)  # [B, P]
    return (total.view(b, -1, c) / count.unsqueeze(-1)).transpose(1, 2).contiguous()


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


HISTORY_KEYS: tuple[str, ...] = ("prev_img", "prev_lidar2img", "prev2lidar", "prev_valid")


def align_previous_bev(prev: Tensor, prev2lidar: Tensor, grid: BEVGrid) -> Tensor:
    """A previous frame's BEV ``[B, D, r, c]`` resampled onto this frame's cells.

    Each current cell centre (z = 0) is taken into the previous lidar frame with
    ``inverse(prev2lidar)`` and the previous BEV is sampled there (bilinear, zeros outside the
    grid), as BEVFormer aligns its history BEV by ego motion.
    """

    b, _, rows, cols = prev.shape
    centres = bev_cell_centres(grid, (rows, cols)).to(prev).flatten(0, 1)  # [R*C, 2]
    homo = torch.cat(
        [centres, centres.new_zeros(len(centres), 1), centres.new_ones(len(centres), 1)], -1
    )
    lidar2prev = torch.linalg.inv(prev2lidar.to(prev.dtype))
    there = torch.einsum("bij,pj->bpi", lidar2prev, homo)[..., :2]  # [B, R*C, 2]
    lo = there.new_tensor([grid.x_min, grid.y_min])
    span = there.new_tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    norm = (2 * (there - lo) / span - 1).view(b, rows, cols, 2)  # grid_sample's (x=col, y=row)
    return F.grid_sample(prev, norm, mode="bilinear", padding_mode="zeros", align_corners=False)


class TemporalFusion(nn.Module):
    """This frame's BEV plus ``frames`` aligned previous ones: ``bev + fuse([bev, aligned...])``.

    The fusion ends in a dilated 3x3 convolution, so it compares cells up to 3 cells (6 m on the
    default 2 m raster) apart: a 10 m/s agent moves 2.5 cells between keyframes. Its last
    convolution starts at zero, so a temporal model starts as its single-frame self. History
    frames before a scene's first frame (``prev_valid`` False) count as zeros.
    """

    def __init__(self, grid: BEVGrid, dim: int, frames: int = 1) -> None:
        super().__init__()
        if frames < 1:
            raise ValueError(f"TemporalFusion needs at least one previous frame, got {frames}")
        self.grid = grid
        self.frames = frames
        self.fuse = nn.Sequential(
            nn.Conv2d((frames + 1) * dim, dim, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(dim, dim, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(dim, dim, 3, padding=2, dilation=2),
        )
        nn.init.zeros_(self.fuse[-1].weight)
        nn.init.zeros_(self.fuse[-1].bias)

    def forward(self, bev: Tensor, prev: Tensor, prev2lidar: Tensor, prev_valid: Tensor) -> Tensor:
        """``prev [B, T, D, r, c]``, ``prev2lidar [B, T, 4, 4]``, ``prev_valid [B, T]``."""
        b, t = prev.shape[:2]
        if t != self.frames:
            raise ValueError(f"TemporalFusion expects {self.frames} previous frames, got {t}")
        aligned = align_previous_bev(prev.flatten(0, 1), prev2lidar.flatten(0, 1), self.grid)
        aligned = aligned * prev_valid.to(aligned.dtype).reshape(-1, 1, 1, 1)
        return bev + self.fuse(torch.cat([bev, aligned.view(b, -1, *bev.shape[2:])], dim=1))


class HistoryBEV(nn.Module):
    """The previous keyframes' BEV, without gradients (BEVFormer's ``obtain_history_bev``).

    The adversary's image noise is on the current frame only; the history stays clean, as in
    UniAD's temporal queue. Because the history does not depend on the noise, the result is
    kept for the batch it was computed from and reused while that batch's ``prev_img`` and the
    backbone and BEV weights are unchanged (checked by tensor identity and autograd version
    counters): the K forwards of a PGD inner loop and the forward on its final noise compute it
    once, not K + 1 times.
    """

    def __init__(self, frames: int, model: str) -> None:
        super().__init__()
        self.frames = frames
        self.model = model
        self._img: Tensor | None = None  # held, so its id cannot be reused by a new batch
        self._key: tuple[Any, ...] | None = None
        self._value: Tensor | None = None

    def forward(self, backbone: nn.Module, bev: BEVEncoder, batch: Mapping[str, Any]) -> Tensor:
        missing = [k for k in HISTORY_KEYS if k not in batch]
        if missing:
            raise KeyError(
                f"{self.model}(history={self.frames}) needs {self.frames} previous keyframe(s) "
                f"in the batch ({', '.join(missing)} missing): set data.history: {self.frames} "
                f"(NuScenesDataModule(history={self.frames}))"
            )
        img = batch["prev_img"]
        if img.dim() != 6 or img.shape[1] != self.frames:
            raise ValueError(
                f"{self.model}(history={self.frames}) needs batch['prev_img'] of shape "
                f"[B, {self.frames}, N, 3, H, W], got {tuple(img.shape)}: set data.history: "
                f"{self.frames}"
            )
        weights = [p for m in (backbone, bev) for p in m.parameters()]
        key = (
            img._version, backbone.training, bev.training,
            tuple(p._version for p in weights), tuple(p.data_ptr() for p in weights),
            torch.is_autocast_enabled(img.device.type),
        )  # fmt: skip
        if self._img is img and self._key == key and self._value is not None:
            return self._value
        with torch.no_grad():
            flat = img.flatten(0, 1)
            lidar2img = batch["prev_lidar2img"].flatten(0, 1)
            out = bev(backbone(flat), lidar2img, tuple(img.shape[-2:]))
        value = out.view(img.shape[0], self.frames, *out.shape[1:])
        self._img, self._key, self._value = img, key, value
        return value


def temporal_parts(
    grid: BEVGrid, dim: int, history: int, model: str
) -> tuple[HistoryBEV | None, TemporalFusion | None]:
    """A model's ``(history_bev, temporal_fusion)`` for ``history`` previous keyframes (0: none)."""
    if history < 0:
        raise ValueError(f"{model}: history must be >= 0 keyframes, got {history}")
    if history == 0:
        return None, None
    return HistoryBEV(history, model), TemporalFusion(grid, dim, history)


def fuse_history(
    bev: Tensor,
    history_bev: HistoryBEV | None,
    fusion: TemporalFusion | None,
    backbone: nn.Module,
    encoder: BEVEncoder,
    batch: Mapping[str, Any],
) -> Tensor:
    """This frame's BEV with the history fused in; unchanged for a single-frame model."""
    if history_bev is None or fusion is None:
        return bev
    prev = history_bev(backbone, encoder, batch)
    return fusion(bev, prev, batch["prev2lidar"], batch["prev_valid"])
