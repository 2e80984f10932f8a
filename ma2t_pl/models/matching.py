"""Hungarian set matching of queries to ground truth, and the costs the mini models match on.

Matching runs on CPU with :func:`scipy.optimize.linear_sum_assignment` (it is not
differentiable and not on the autograd path); indices come back on the cost's device.
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from ma2t_pl.models.layers import encode_boxes

Match = tuple[Tensor, Tensor]  # (query indices, target indices), equal length


def hungarian(cost: Tensor) -> Match:
    """Minimum-cost assignment for a ``[Q, G]`` cost; ``min(Q, G)`` pairs."""

    if cost.dim() != 2:
        raise ValueError(f"hungarian expects a [Q, G] cost matrix, got {tuple(cost.shape)}")
    if not torch.isfinite(cost).all():
        raise ValueError("hungarian got a cost matrix with NaN or inf entries")
    rows, cols = linear_sum_assignment(cost.detach().float().cpu().numpy())
    device = cost.device
    return (
        torch.as_tensor(rows, dtype=torch.long, device=device),
        torch.as_tensor(cols, dtype=torch.long, device=device),
    )


def classification_cost(logits: Tensor, labels: Tensor) -> Tensor:
    """``-p(label)`` per (query, target): ``logits [Q, K+1]``, ``labels [G]`` -> ``[Q, G]``."""

    return -logits.softmax(-1)[:, labels]


def detection_cost(
    logits: Tensor,
    code: Tensor,
    gt_labels: Tensor,
    gt_code: Tensor,
    cls_weight: float = 2.0,
    box_weight: float = 0.25,
) -> Tensor:
    """DETR3D-style cost: weighted class cost plus L1 over the box code (centre in metres)."""

    box = torch.cdist(code[:, :8], gt_code[:, :8], p=1)  # velocities do not steer matching
    return cls_weight * classification_cost(logits, gt_labels) + box_weight * box


def polyline_distance(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean point L1 ``[Q, G]`` between polylines ``[Q, P, 2]`` and ``[G, P, 2]``.

    A polyline and its reverse are the same map element, so the smaller of the two is taken.
    """

    flat = pred.flatten(1)
    fwd = torch.cdist(flat, gt.flatten(1), p=1)
    rev = torch.cdist(flat, gt.flip(1).flatten(1), p=1)
    return torch.minimum(fwd, rev) / (2 * pred.shape[1])


def polyline_cost(
    logits: Tensor,
    points: Tensor,
    gt_labels: Tensor,
    gt_points: Tensor,
    cls_weight: float = 2.0,
    pts_weight: float = 5.0,
) -> Tensor:
    """VAD-style map cost: class cost plus direction-free point L1 (points in grid units)."""

    return cls_weight * classification_cost(logits, gt_labels) + pts_weight * polyline_distance(
        points, gt_points
    )


def match_detections(
    logits: Tensor, code: Tensor, gt_boxes: Tensor, gt_labels: Tensor, agent_mask: Tensor
) -> list[Match]:
    """Per sample, detection queries matched to real agents (target indices into ``A``).

    ``logits [B, Q, K+1]``, ``code [B, Q, 10]``, ``gt_boxes [B, A, 9]``, ``gt_labels [B, A]``,
    ``agent_mask [B, A]``.
    """

    matches = []
    for b in range(logits.shape[0]):
        idx = agent_mask[b].nonzero().squeeze(1)
        cost = detection_cost(logits[b], code[b], gt_labels[b, idx], encode_boxes(gt_boxes[b, idx]))
        q, g = hungarian(cost)
        matches.append((q, idx[g]))
    return matches


def match_polylines(
    logits: Tensor, points: Tensor, gt_points: Tensor, gt_labels: Tensor
) -> list[Match]:
    """Per sample, map vector queries matched to real polylines (``gt_labels >= 0``).

    ``points [B, V, P, 2]`` and ``gt_points [B, G, P, 2]`` in the same units.
    """

    matches = []
    for b in range(logits.shape[0]):
        idx = (gt_labels[b] >= 0).nonzero().squeeze(1)
        cost = polyline_cost(logits[b], points[b], gt_labels[b, idx], gt_points[b, idx])
        q, g = hungarian(cost)
        matches.append((q, idx[g]))
    return matches
