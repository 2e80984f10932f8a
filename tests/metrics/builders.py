"""Tiny hand-made batches and model outputs in the ``datamodules/spec.py`` layout, for metric tests.

Only the fields the metrics read are filled; every value a test does not set is a neutral default
(agents are 2 x 4 m cars standing at the origin with all future steps annotated, the ego stands).
"""

from __future__ import annotations

from typing import Any

import torch

from datamodules import spec


def make_batch(b: int = 1, a: int = 0, **fields: Any) -> dict[str, Any]:
    """A batch of ``b`` samples with ``a`` agent slots, overridden by ``fields``."""

    boxes = torch.zeros(b, a, 9)
    boxes[..., 3], boxes[..., 4], boxes[..., 5] = 2.0, 4.0, 1.5
    hb, wb = spec.DEFAULT_BEV_GRID.shape
    batch: dict[str, Any] = {
        "gt_boxes": boxes,
        "gt_labels": torch.zeros(b, a, dtype=torch.long),
        "gt_instance": torch.arange(a).repeat(b, 1),
        "agent_mask": torch.ones(b, a, dtype=torch.bool),
        "agent_fut_traj": torch.zeros(b, a, spec.AGENT_FUTURE_STEPS, 2),
        "agent_fut_yaw": torch.zeros(b, a, spec.AGENT_FUTURE_STEPS),
        "agent_fut_mask": torch.ones(b, a, spec.AGENT_FUTURE_STEPS),
        "ego_fut_traj": torch.zeros(b, spec.PLAN_STEPS, 2),
        "ego_fut_mask": torch.ones(b, spec.PLAN_STEPS),
        "map_masks": torch.zeros(b, len(spec.MAP_CLASSES), hb, wb),
        "occ_future": torch.zeros(b, spec.OCC_FRAMES, hb, wb),
        "scene_index": torch.zeros(b, dtype=torch.long),
        "frame_index": torch.arange(b),
        "timestamp": torch.arange(b) * 500_000,
    }
    batch.update(fields)
    return batch


def make_outputs(b: int = 1, q: int = 0, **fields: Any) -> dict[str, Any]:
    """Model outputs for ``b`` samples with ``q`` detection queries, overridden by ``fields``."""

    hb, wb = spec.DEFAULT_BEV_GRID.shape
    boxes = torch.zeros(b, q, 9)
    boxes[..., 3], boxes[..., 4], boxes[..., 5] = 2.0, 4.0, 1.5
    outputs: dict[str, Any] = {
        "det_boxes": boxes,
        "det_scores": torch.ones(b, q),
        "det_labels": torch.zeros(b, q, dtype=torch.long),
        "map_seg": torch.full((b, len(spec.MAP_CLASSES), hb, wb), -1.0),
        "motion_trajs": torch.zeros(b, q, 6, spec.AGENT_FUTURE_STEPS, 2),
        "motion_scores": torch.zeros(b, q, 6),
        "occ_logits": torch.full((b, spec.OCC_FRAMES, hb, wb), -1.0),
        "plan_traj": torch.zeros(b, spec.PLAN_STEPS, 2),
    }
    outputs.update(fields)
    return outputs
