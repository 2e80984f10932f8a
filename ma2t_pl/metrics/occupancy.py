"""Future occupancy IoU, UniAD-style, over the ``spec.OCC_FRAMES`` frames (current + future).

``IoU = TP / (TP + FP + FN)`` summed over every cell of every frame of every sample, with the
prediction ``occ_logits > 0`` and the target ``occ_future > 0.5``. Two areas:

* ``occ_iou_near``: cells whose centre lies in the ``near_size_m`` x ``near_size_m`` square
  (30 x 30 m, as UniAD) centred on the lidar origin;
* ``occ_iou_far``: the *whole* BEV grid. UniAD's "far" is 100 x 100 m; here it is whatever the
  grid covers (``spec.DEFAULT_BEV_GRID``: 64 x 64 m, 48 m ahead), so the numbers are not comparable with it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch


def near_window(grid: spec.BEVGrid, size_m: float) -> Tensor:
    """Boolean ``[H, W]`` mask of the cells whose centre is within ``size_m / 2`` of the origin."""

    half = size_m / 2
    xs = grid.x_min + (torch.arange(grid.width, dtype=torch.float64) + 0.5) * grid.resolution
    ys = grid.y_min + (torch.arange(grid.height, dtype=torch.float64) + 0.5) * grid.resolution
    return (ys.abs() < half)[:, None] & (xs.abs() < half)[None, :]


def occupancy_counts(pred: Tensor, target: Tensor, region: Tensor) -> Tensor:
    """``[TP, FP, FN]`` of boolean ``[B, F, H, W]`` maps inside the ``[H, W]`` region."""

    pred = pred & region
    target = target & region
    tp = (pred & target).sum()
    fp = (pred & ~target).sum()
    fn = (~pred & target).sum()
    return torch.stack([tp, fp, fn])


class OccupancyIoU(Metric):
    """Occupancy IoU near (30 x 30 m) and over the full grid.

    Example:
        >>> grid = spec.BEVGrid(-2.0, 2.0, -2.0, 2.0, 1.0)
        >>> m = OccupancyIoU(grid, near_size_m=2.0)  # near = the 2 x 2 central cells
        >>> logits = torch.full((1, 5, 4, 4), -1.0); logits[:, :, 1, 1] = 1.0; logits[:, :, 0, 0] = 1.0
        >>> target = torch.zeros(1, 5, 4, 4); target[:, :, 1, 1] = 1.0
        >>> m.update({"occ_logits": logits}, {"occ_future": target})
        >>> out = m.compute()
        >>> float(out["occ_iou_near"]), float(out["occ_iou_far"])
        (1.0, 0.5)
    """

    higher_is_better = True
    is_differentiable = False
    full_state_update = False

    def __init__(
        self, grid: spec.BEVGrid = spec.DEFAULT_BEV_GRID, near_size_m: float = 30.0, **kwargs: Any
    ) -> None:
        super().__init__(**kwargs)
        if near_size_m <= 0:
            raise ValueError(f"OccupancyIoU near_size_m must be positive, got {near_size_m}")
        window = near_window(grid, near_size_m)
        if not window.any():
            raise ValueError(f"OccupancyIoU: no cell of {grid} lies in the {near_size_m} m window")
        self.grid = grid
        self.near_size_m = near_size_m
        self.register_buffer("near", window, persistent=False)
        self.add_state(
            "near_counts", default=torch.zeros(3, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state(
            "far_counts", default=torch.zeros(3, dtype=torch.float64), dist_reduce_fx="sum"
        )

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> None:
        shape = (None, spec.OCC_FRAMES, *self.grid.shape)
        logits = field(outputs, "occ_logits", "outputs", shape)
        target = field(batch, "occ_future", "batch", shape)
        same_batch(logits, target)
        pred, truth = logits > 0, target > 0.5
        if "occ_mask" in batch:  # frames past the scene's end are unknown, not empty
            known = batch["occ_mask"].to(target.device)[..., None, None] > 0
            pred, truth = pred & known, truth & known
        everywhere = torch.ones_like(self.near)
        self.near_counts += occupancy_counts(pred, truth, self.near).to(self.near_counts.dtype)
        self.far_counts += occupancy_counts(pred, truth, everywhere).to(self.far_counts.dtype)

    def compute(self) -> dict[str, Tensor]:
        return {
            "occ_iou_near": (self.near_counts[0] / self.near_counts.sum()).float(),
            "occ_iou_far": (self.far_counts[0] / self.far_counts.sum()).float(),
        }
