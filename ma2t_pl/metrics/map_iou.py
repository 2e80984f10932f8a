"""BEV map segmentation IoU per class, UniAD-style (dataset-level sums, not per-sample means).

``IoU_c = sum_samples |P_c & G_c| / sum_samples |P_c | G_c|`` with ``P_c = map_seg_c > 0`` (logits)
and ``G_c = map_masks_c > 0.5``, one value per class of ``spec.MAP_CLASSES`` (``map_iou_<class>``)
and their mean ``map_miou``. A class whose union is empty over the whole data is NaN.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch


def binary_overlaps(pred: Tensor, target: Tensor, dims: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """``(intersection, union)`` pixel counts of boolean masks, summed over ``dims``."""

    return (pred & target).sum(dims), (pred | target).sum(dims)


class MapIoU(Metric):
    """IoU per map class from segmentation logits.

    Example:
        >>> m = MapIoU()
        >>> logits = torch.full((1, 3, 2, 2), -1.0); logits[0, :, 0, :] = 1.0  # top row predicted
        >>> masks = torch.zeros(1, 3, 2, 2); masks[0, :, :, 0] = 1.0  # left column true
        >>> m.update({"map_seg": logits}, {"map_masks": masks})
        >>> round(float(m.compute()["map_iou_drivable_area"]), 4)  # 1 / 3
        0.3333
    """

    higher_is_better = True
    is_differentiable = False
    full_state_update = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        n = len(spec.MAP_CLASSES)
        self.add_state(
            "intersection", default=torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state("union", default=torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> None:
        n = len(spec.MAP_CLASSES)
        logits = field(outputs, "map_seg", "outputs", (None, n, None, None))
        masks = field(batch, "map_masks", "batch", (None, n, None, None))
        same_batch(logits, masks)
        if logits.shape != masks.shape:
            raise ValueError(
                f"outputs['map_seg'] {list(logits.shape)} and batch['map_masks'] "
                f"{list(masks.shape)} must be on the same BEV grid"
            )
        inter, union = binary_overlaps(logits > 0, masks > 0.5, dims=(0, 2, 3))
        self.intersection += inter.to(self.intersection.dtype)
        self.union += union.to(self.union.dtype)

    def compute(self) -> dict[str, Tensor]:
        iou = (self.intersection / self.union).float()
        out = {f"map_iou_{name}": iou[i] for i, name in enumerate(spec.MAP_CLASSES)}
        out["map_miou"] = iou.nanmean()
        return out
