"""Centre-heatmap proposals for query-based detection (CenterPoint targets, TransFusion queries).

A dense per-class BEV heatmap learns fast (Gaussian targets, CenterNet focal loss); its top-K
peaks seed the detection queries with the BEV feature at the peak and the peak's position, and
boxes are regressed as offsets from the peak cell. The queries stay queries: they are refined by
attention and carry on into Motion/Occ/Plan like learned ones would.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import BEVGrid
from ma2t_pl.models.bev import bev_cell_centres, bev_cell_size
from ma2t_pl.models.layers import CrossAttention, SelfAttention, grid_to_unit, mlp
from ma2t_pl.models.losses import VELOCITY_BOX_CODE_WEIGHTS, detection_set_loss
from ma2t_pl.models.matching import Match

# Initial heatmap probability (CenterPoint's bias init -2.19): the loss starts balanced.
HEATMAP_PRIOR = 0.1


def centre_cells(xy: Tensor, grid: BEVGrid, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """``(flat cell index, inside)`` of lidar-frame points ``xy [..., 2]`` on a ``size`` raster.

    Points outside the grid get the nearest border cell and ``inside`` False.
    """

    rows, cols = size
    cell = xy.new_tensor(bev_cell_size(grid, size))
    ij = ((xy - xy.new_tensor([grid.x_min, grid.y_min])) / cell).floor().long()  # (col, row)
    inside = (ij >= 0).all(-1) & (ij[..., 0] < cols) & (ij[..., 1] < rows)
    col, row = ij[..., 0].clamp(0, cols - 1), ij[..., 1].clamp(0, rows - 1)
    return row * cols + col, inside


def read_cells(maps: Tensor, index: Tensor) -> Tensor:
    """``maps [B, K, R, C]`` at flat cell indices ``index [B, N]`` -> ``[B, N, K]``."""
    return (
        maps.flatten(2).gather(2, index.unsqueeze(1).expand(-1, maps.shape[1], -1)).transpose(1, 2)
    )


def centre_heatmap_targets(
    gt_boxes: Tensor,
    gt_labels: Tensor,
    agent_mask: Tensor,
    grid: BEVGrid,
    size: tuple[int, int],
    num_classes: int,
    sigma: float = 1.0,
) -> Tensor:
    """``[B, K, R, C]`` heatmaps: a Gaussian (``sigma`` cells) around each agent's centre cell.

    The Gaussian is centred on the cell that contains the box centre, so that cell is exactly 1
    (the focal loss's positive); agents outside the grid leave no mark.
    """

    rows, cols = size
    cell = gt_boxes.new_tensor(bev_cell_size(grid, size))
    index, inside = centre_cells(gt_boxes[..., :2], grid, size)
    inside = agent_mask & inside
    cells = bev_cell_centres(grid, size).to(gt_boxes)  # [R, C, 2]
    centre = cells.flatten(0, 1)[index]  # [B, A, 2]: the centre of the agent's cell
    # The Gaussian is separable: one exp per column and per row instead of per cell.
    dx = (cells[0, :, 0] - centre[..., 0:1]) / cell[0]  # [B, A, C]
    dy = (cells[:, 0, 1] - centre[..., 1:2]) / cell[1]  # [B, A, R]
    gx = torch.exp(-(dx**2) / (2 * sigma**2))
    gy = torch.exp(-(dy**2) / (2 * sigma**2)) * inside.unsqueeze(-1).to(gt_boxes.dtype)
    gauss = (gy.unsqueeze(-1) * gx.unsqueeze(-2)).flatten(2)  # [B, A, R*C]
    # per class, the max over that class's agents (0 where it has none)
    index = gt_labels.clamp(min=0).unsqueeze(-1).expand_as(gauss)
    heat = gauss.new_zeros(gauss.shape[0], num_classes, rows * cols)
    return heat.scatter_reduce_(1, index, gauss, reduce="amax").view(-1, num_classes, rows, cols)


def focal_heatmap_loss(
    logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0
) -> Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of peaks (at least 1)."""

    prob = logits.sigmoid().clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).to(logits.dtype)
    pos_term = -F.logsigmoid(logits) * (1 - prob) ** alpha * pos
    neg_term = -F.logsigmoid(-logits) * prob**alpha * (1 - target) ** beta * (1 - pos)
    return (pos_term.sum() + neg_term.sum()) / pos.sum().clamp(min=1.0)


def heatmap_peaks(logits: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Top-``k`` local maxima (3x3) of the class-max heatmap: ``(scores, labels, flat cell index)``.

    ``logits [B, K, R, C]``; each ``[B, k]``. Scores are probabilities; a cell gives one peak.
    """

    b, _, rows, cols = logits.shape
    if k > rows * cols:
        raise ValueError(f"heatmap_peaks: {k} queries but only {rows * cols} BEV cells")
    prob, labels = logits.detach().sigmoid().max(dim=1)  # [B, R, C]
    is_peak = F.max_pool2d(prob.unsqueeze(1), 3, stride=1, padding=1).squeeze(1) == prob
    ranked = torch.where(is_peak, prob, prob - 1.0).flatten(1)  # non-peaks rank below all peaks
    _, index = ranked.topk(k, dim=1)
    return prob.flatten(1).gather(1, index), labels.flatten(1).gather(1, index), index


class HeatmapQueries(nn.Module):
    """BEV features -> class heatmap logits and ``num_queries`` queries seeded at its peaks.

    A query is the BEV feature at its peak cell plus embeddings of the peak's position and class,
    then ``layers`` rounds of self-attention and attention to the BEV tokens.
    """

    def __init__(
        self,
        dim: int,
        num_classes: int,
        num_queries: int,
        grid: BEVGrid,
        size: tuple[int, int],
        layers: int = 2,
    ) -> None:
        super().__init__()
        self.grid = grid
        self.num_queries = num_queries
        self.heat = nn.Sequential(
            nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(dim, num_classes, 1)
        )
        nn.init.constant_(self.heat[-1].bias, -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))
        self.register_buffer("cells", bev_cell_centres(grid, size).flatten(0, 1), persistent=False)
        self.pos = mlp(2, dim, dim)
        self.cls_embed = nn.Embedding(num_classes, dim)
        self.self_attn = nn.ModuleList(SelfAttention(dim) for _ in range(layers))
        self.cross_attn = nn.ModuleList(CrossAttention(dim) for _ in range(layers))

    def forward(
        self, bev: Tensor, tokens: Tensor, extra: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``(heat logits [B, K, R, C], queries [B, Q + E, D], peak xy [B, Q, 2], scores, labels)``.

        ``extra [B, E, D]`` queries (UniAD's ego query) ride along after the peak queries.
        """

        heat = self.heat(bev)
        scores, labels, index = heatmap_peaks(heat, self.num_queries)
        peak_xy = self.cells[index]  # [B, Q, 2]
        feat = tokens.gather(1, index.unsqueeze(-1).expand(-1, -1, tokens.shape[-1]))
        x = feat + self.pos(grid_to_unit(peak_xy, self.grid)) + self.cls_embed(labels)
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        for sa, ca in zip(self.self_attn, self.cross_attn, strict=True):
            x = ca(sa(x), tokens)
        return heat, x, peak_xy, scores, labels


class PeakBoxHead(nn.Module):
    """Class logits (classes + no-object last) and box code per query, centre = peak + offset."""

    def __init__(self, dim: int, num_classes: int) -> None:
        super().__init__()
        self.cls = mlp(dim, dim, num_classes + 1)
        self.reg = mlp(dim, dim, 10)

    def forward(self, queries: Tensor, peak_xy: Tensor) -> tuple[Tensor, Tensor]:
        """``(logits [B, Q, K+1], code [B, Q, 10])`` with the centre in metres."""

        raw = self.reg(queries)
        return self.cls(queries), torch.cat([peak_xy + raw[..., :2], raw[..., 2:]], dim=-1)


def peak_detection_loss(
    heat: Tensor,
    logits: Tensor,
    code: Tensor,
    batch: Mapping[str, Any],
    matches: list[Match],
    grid: BEVGrid,
    velocity_map: Tensor | None = None,
    offset_map: Tensor | None = None,
) -> Tensor:
    """The detection loss of heatmap-seeded queries: matched set loss + the heatmap's focal loss
    (+ the dense losses of a :class:`DenseVelocityHead`'s and a :class:`DenseOffsetHead`'s map)."""
    boxes, labels = batch["gt_boxes"], batch["gt_labels"]
    sets = detection_set_loss(logits, code, boxes, labels, matches, VELOCITY_BOX_CODE_WEIGHTS)
    target = centre_heatmap_targets(
        boxes, labels, batch["agent_mask"], grid, tuple(heat.shape[-2:]), heat.shape[1]
    )
    loss = sets + focal_heatmap_loss(heat, target)
    if velocity_map is not None:
        loss = loss + dense_velocity_loss(velocity_map, boxes, batch["agent_mask"], grid)
    if offset_map is not None:
        loss = loss + dense_offset_loss(offset_map, boxes, batch["agent_mask"], grid)
    return loss


class CellMapHead(nn.Module):
    """A dense two-channel BEV regression map, read at the cells holding given points.

    CenterPoint's dense heads: supervised at *every* agent's centre cell (:func:`dense_cell_loss`)
    rather than through the one matched query among ten box terms. The last convolution starts
    at zero, so a model starts as without the head.
    """

    def __init__(self, dim: int, grid: BEVGrid, size: tuple[int, int]) -> None:
        super().__init__()
        self.grid = grid
        self.size = size
        self.net = nn.Sequential(
            nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(dim, 2, 1)
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, bev: Tensor) -> Tensor:
        """``bev [B, D, R, C]`` -> map ``[B, 2, R, C]``."""
        return self.net(bev)

    def at(self, cell_map: Tensor, xy: Tensor) -> Tensor:
        """The map at the cells holding ``xy [B, Q, 2]`` -> ``[B, Q, 2]``."""
        return read_cells(cell_map, centre_cells(xy, self.grid, self.size)[0])


class DenseVelocityHead(CellMapHead):
    """CenterPoint's velocity regression: a BEV map of (vx, vy) in m/s, read at the peaks.

    Straight from the (history-fused) BEV, where an agent's motion shows as the difference
    between the aligned frames. A query's velocity is the map at its peak cell plus the box
    head's residual.
    """


class DenseOffsetHead(CellMapHead):
    """CenterPoint's centre-offset regression: a BEV map of each agent's centre minus the centre
    of the cell holding it (m), read at the peaks.

    A peak marks a whole BEV cell (2 m on the default grid); with the offset regressed from the
    attended query alone the centres stayed 0.85 m off on average, about what the cell's own
    spread gives (0.77 m). This map learns the offset densely from the BEV features at the cell.
    A query's centre is its peak cell's centre plus the map there plus the box head's residual.
    """


def dense_cell_loss(
    cell_map: Tensor, target: Tensor, gt_boxes: Tensor, agent_mask: Tensor, grid: BEVGrid
) -> Tensor:
    """Mean L1 (summed over the two channels) of the map at each real agent's centre cell against
    ``target [B, A, 2]``. Agents outside the grid are left out; with none, the loss is zero
    (and keeps the graph)."""

    size = (cell_map.shape[-2], cell_map.shape[-1])
    index, inside = centre_cells(gt_boxes[..., :2], grid, size)
    pred = read_cells(cell_map, index)
    keep = (agent_mask.bool() & inside).unsqueeze(-1).to(pred.dtype)  # [B, A, 1]
    error = ((pred - target).abs() * keep).sum()
    return error / keep.sum().clamp(min=1.0)


def dense_velocity_loss(
    velocity_map: Tensor, gt_boxes: Tensor, agent_mask: Tensor, grid: BEVGrid
) -> Tensor:
    """:func:`dense_cell_loss` against each agent's (vx, vy), m/s."""
    return dense_cell_loss(velocity_map, gt_boxes[..., 7:9], gt_boxes, agent_mask, grid)


def dense_offset_loss(
    offset_map: Tensor, gt_boxes: Tensor, agent_mask: Tensor, grid: BEVGrid
) -> Tensor:
    """:func:`dense_cell_loss` against each agent's centre minus its centre cell's centre, m."""
    size = (offset_map.shape[-2], offset_map.shape[-1])
    index, _ = centre_cells(gt_boxes[..., :2], grid, size)
    cell_centres = bev_cell_centres(grid, size).to(gt_boxes).flatten(0, 1)[index]  # [B, A, 2]
    return dense_cell_loss(offset_map, gt_boxes[..., :2] - cell_centres, gt_boxes, agent_mask, grid)


def add_at_peaks(
    head: CellMapHead | None, bev: Tensor, code: Tensor, peak_xy: Tensor, first: int
) -> tuple[Tensor, Tensor | None]:
    """``(box code with the head's map at each peak added to code[..., first:first + 2], map)``.

    Without a head (the default models) the code is returned as it is, with no map.
    """

    if head is None:
        return code, None
    cell_map = head(bev)
    added = code[..., first : first + 2] + head.at(cell_map, peak_xy)
    return torch.cat([code[..., :first], added, code[..., first + 2 :]], dim=-1), cell_map


def add_dense_velocity(
    head: DenseVelocityHead | None, bev: Tensor, code: Tensor, peak_xy: Tensor
) -> tuple[Tensor, Tensor | None]:
    """The velocity map at each peak added to the code's (vx, vy): :func:`add_at_peaks`."""
    return add_at_peaks(head, bev, code, peak_xy, first=8)


def add_dense_offset(
    head: DenseOffsetHead | None, bev: Tensor, code: Tensor, peak_xy: Tensor
) -> tuple[Tensor, Tensor | None]:
    """The offset map at each peak added to the code's centre (x, y): :func:`add_at_peaks`."""
    return add_at_peaks(head, bev, code, peak_xy, first=0)
