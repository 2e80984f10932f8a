"""Per-frame rows of detections and ground truth, kept as ``"cat"`` states for dataset-level metrics.

Detection mAP and the tracking metric need every box of every frame at ``compute()`` time (after a
DDP gather), not running sums. :class:`FrameBoxesMetric` stores, for each sample, one key row
(scene index, frame index, timestamp, box counts, the ego's next waypoint) and its predicted and
ground-truth box rows; :meth:`FrameBoxesMetric.frames` rebuilds one :class:`FrameBoxes` per sample,
sorted by (scene, frame). A (scene, frame) seen twice — a sampler that repeats samples to even out
ranks — is kept once (its first copy).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from ma2t_pl.metrics.inputs import field, same_batch


@dataclass(frozen=True)
class FrameBoxes:
    """One sample's boxes (lidar frame of that sample) and where the ego goes next."""

    scene: int
    frame: int
    timestamp_us: int
    ego_next: Tensor  # [2] ego position at the next keyframe (ego_fut_traj[0])
    ego_next_valid: bool
    pred_xy: Tensor  # [P, 2]
    pred_vel: Tensor  # [P, 2]
    pred_score: Tensor  # [P]
    pred_label: Tensor  # [P]
    gt_xy: Tensor  # [G, 2]
    gt_label: Tensor  # [G]
    gt_instance: Tensor  # [G]


def _rows(state: Tensor | list[Tensor], width: int, dtype: torch.dtype) -> Tensor:
    """A list state (or its synced concatenation) as one ``[N, width]`` tensor on the CPU."""

    if isinstance(state, list) and not state:
        return torch.zeros(0, width, dtype=dtype)
    return dim_zero_cat(state).reshape(-1, width).cpu()


class FrameBoxesMetric(Metric):
    """Base of metrics computed from all frames' boxes; subclasses implement ``compute``."""

    is_differentiable = False
    full_state_update = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        for name in ("frame_keys", "frame_ego", "pred_rows", "pred_labels", "gt_rows", "gt_ids"):
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> None:
        boxes = field(outputs, "det_boxes", "outputs", (None, None, 9))
        scores = field(outputs, "det_scores", "outputs", (None, boxes.shape[1]))
        labels = field(outputs, "det_labels", "outputs", (None, boxes.shape[1]))
        gt_boxes = field(batch, "gt_boxes", "batch", (None, None, 9))
        gt_labels = field(batch, "gt_labels", "batch", (None, gt_boxes.shape[1]))
        gt_instance = field(batch, "gt_instance", "batch", (None, gt_boxes.shape[1]))
        agent_mask = field(batch, "agent_mask", "batch", (None, gt_boxes.shape[1])).bool()
        ego_fut = field(batch, "ego_fut_traj", "batch", (None, None, 2))
        ego_mask = field(batch, "ego_fut_mask", "batch", (None, None))
        keys = [
            field(batch, k, "batch", (None,)) for k in ("scene_index", "frame_index", "timestamp")
        ]
        b = same_batch(boxes, scores, labels, gt_boxes, gt_labels, agent_mask, ego_fut, *keys)
        n_pred = torch.full((b,), boxes.shape[1], dtype=torch.long, device=boxes.device)
        n_gt = agent_mask.sum(1).long()
        key_cols = [k.long().to(boxes.device) for k in keys]
        self.frame_keys.append(torch.stack([*key_cols, n_pred, n_gt], dim=1))
        self.frame_ego.append(
            torch.cat([ego_fut[:, 0].float(), (ego_mask[:, :1] > 0.5).float()], dim=1)
        )
        self.pred_rows.append(
            torch.cat([boxes[..., 0:2], boxes[..., 7:9], scores[..., None]], dim=-1)
            .float()
            .flatten(0, 1)
        )
        self.pred_labels.append(labels.long().flatten())
        self.gt_rows.append(gt_boxes[agent_mask][:, 0:2].float())
        self.gt_ids.append(torch.stack([gt_labels[agent_mask], gt_instance[agent_mask]], 1).long())

    def frames(self) -> list[FrameBoxes]:
        """Every distinct sample once, sorted by (scene, frame), with its tensors on the CPU."""

        keys = _rows(self.frame_keys, 5, torch.long)
        ego = _rows(self.frame_ego, 3, torch.float32)
        preds = _rows(self.pred_rows, 5, torch.float32)
        pred_labels = _rows(self.pred_labels, 1, torch.long)[:, 0]
        gts = _rows(self.gt_rows, 2, torch.float32)
        gt_ids = _rows(self.gt_ids, 2, torch.long)
        pred_end = keys[:, 3].cumsum(0).tolist()
        gt_end = keys[:, 4].cumsum(0).tolist()
        if keys.shape[0] and (pred_end[-1] != preds.shape[0] or gt_end[-1] != gts.shape[0]):
            raise RuntimeError(f"{type(self).__name__}: frame rows and box rows are out of step")
        seen: dict[tuple[int, int], FrameBoxes] = {}
        for i, (scene, frame, stamp, n_pred, n_gt) in enumerate(keys.tolist()):
            if (scene, frame) in seen:
                continue
            p = slice(pred_end[i] - n_pred, pred_end[i])
            g = slice(gt_end[i] - n_gt, gt_end[i])
            seen[(scene, frame)] = FrameBoxes(
                scene=scene,
                frame=frame,
                timestamp_us=stamp,
                ego_next=ego[i, :2],
                ego_next_valid=bool(ego[i, 2] > 0.5),
                pred_xy=preds[p, 0:2],
                pred_vel=preds[p, 2:4],
                pred_score=preds[p, 4],
                pred_label=pred_labels[p],
                gt_xy=gts[g],
                gt_label=gt_ids[g, 0],
                gt_instance=gt_ids[g, 1],
            )
        return [seen[k] for k in sorted(seen)]
