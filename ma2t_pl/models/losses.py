"""Loss terms of the mini models; each returns a scalar that keeps a graph to its inputs.

A term with nothing to supervise (no matched agent, no valid step) returns an exact zero that
still depends on the prediction, so every module loss always has a gradient path.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ma2t_pl.models.layers import encode_boxes
from ma2t_pl.models.matching import Match

# UniAD's planning collision terms: margins (m) around agent boxes and their weights.
COLLISION_MARGINS: tuple[float, ...] = (0.0, 0.5, 1.0)
COLLISION_WEIGHTS: tuple[float, ...] = (2.5, 1.0, 0.25)
# Box-code L1 weights (x, y, z, log w, log l, log h, sin, cos, vx, vy), as DETR3D's code_weights.
BOX_CODE_WEIGHTS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
# DETR3D's weights but velocity at full weight: the mini models' Motion extrapolates it.
VELOCITY_BOX_CODE_WEIGHTS: tuple[float, ...] = (1.0,) * 10


def _zero(*preds: Tensor) -> Tensor:
    return sum(p.sum() for p in preds) * 0.0


def dice_bce_loss(
    logits: Tensor, target: Tensor, dice_weight: float = 1.0, mask: Tensor | None = None
) -> Tensor:
    """BCE over all cells plus soft dice per (sample, channel) map, averaged.

    ``logits`` and ``target`` are ``[B, K, H, W]``; target in {0, 1}. ``mask`` ``[B, K]`` leaves
    out unknown maps (occupancy frames past a scene's end).
    """

    if logits.shape != target.shape:
        raise ValueError(
            f"dense target shape {tuple(target.shape)} != prediction {tuple(logits.shape)}"
        )
    target = target.to(logits.dtype)
    if mask is None:
        mask = torch.ones(logits.shape[:2], dtype=logits.dtype, device=logits.device)
    mask = mask.to(logits.dtype)
    count = mask.sum().clamp_min(1.0)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean((-2, -1))
    prob = logits.sigmoid().flatten(2)
    tgt = target.flatten(2)
    dice = 1 - (2 * (prob * tgt).sum(-1) + 1) / (prob.sum(-1) + tgt.sum(-1) + 1)
    return ((bce + dice_weight * dice) * mask).sum() / count


def set_classification_loss(
    logits: Tensor,
    matches: list[tuple[Tensor, Tensor]],
    gt_labels: Tensor,
    no_object_weight: float = 0.1,
) -> Tensor:
    """DETR's cross-entropy: matched queries toward their target class, the rest to no-object.

    ``logits [B, Q, K+1]`` (no-object last), ``gt_labels [B, G]``, one match per sample.
    """

    num_classes = logits.shape[-1] - 1
    target = torch.full(logits.shape[:2], num_classes, dtype=torch.long, device=logits.device)
    for b, (q, g) in enumerate(matches):
        target[b, q] = gt_labels[b, g]
    weight = torch.ones(num_classes + 1, dtype=logits.dtype, device=logits.device)
    weight[-1] = no_object_weight
    return F.cross_entropy(logits.flatten(0, 1), target.flatten(), weight=weight)


def gather_matched(
    pred: Tensor, gt: Tensor, matches: list[tuple[Tensor, Tensor]]
) -> tuple[Tensor, Tensor]:
    """Matched rows of ``pred [B, Q, ...]`` and ``gt [B, G, ...]`` stacked over the batch."""

    p = torch.cat([pred[b, q] for b, (q, _) in enumerate(matches)])
    t = torch.cat([gt[b, g] for b, (_, g) in enumerate(matches)])
    return p, t


def weighted_l1_loss(
    pred: Tensor, target: Tensor, weights: tuple[float, ...] | None = None
) -> Tensor:
    """Mean over rows of the (weighted) L1 summed over the last axis; zero for no rows."""

    if pred.shape[0] == 0:
        return _zero(pred)
    diff = (pred - target).abs()
    if weights is not None:
        diff = diff * diff.new_tensor(weights)
    return diff.sum(-1).mean()


def wta_trajectory_loss(
    trajs: Tensor, scores: Tensor, gt: Tensor, mask: Tensor, score_weight: float = 0.5
) -> tuple[Tensor, Tensor]:
    """Winner-takes-all over modes: ADE of the best mode plus CE of the scores toward it.

    ``trajs [N, M, T, 2]``, ``scores [N, M]`` logits, ``gt [N, T, 2]``, ``mask [N, T]``. Rows with
    no valid step are ignored. Returns ``(loss, best mode [N])``.
    """

    mask = mask.to(trajs.dtype)
    dist = (trajs - gt.unsqueeze(1)).norm(dim=-1)  # [N, M, T]
    valid = mask.sum(-1)  # [N]
    ade = (dist * mask.unsqueeze(1)).sum(-1) / valid.clamp(min=1).unsqueeze(-1)  # [N, M]
    best = ade.argmin(-1)
    keep = valid > 0
    if not keep.any():
        return _zero(trajs, scores), best
    best_ade = ade.gather(1, best.unsqueeze(1)).squeeze(1)
    ce = F.cross_entropy(scores, best, reduction="none")
    return (best_ade + score_weight * ce)[keep].mean(), best


def masked_l2_loss(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Mean displacement over valid steps (ADE): ``[B, T, 2]``, mask ``[B, T]``."""

    mask = mask.to(pred.dtype)
    if mask.sum() == 0:
        return _zero(pred)
    return ((pred - gt).norm(dim=-1) * mask).sum() / mask.sum()


def masked_l1_loss(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Mean L1 over valid steps, summed over (x, y): ``[B, T, 2]``, mask ``[B, T]``."""

    mask = mask.to(pred.dtype)
    if mask.sum() == 0:
        return _zero(pred)
    return ((pred - gt).abs().sum(-1) * mask).sum() / mask.sum()


def box_penetration(
    points: Tensor, centres: Tensor, yaws: Tensor, sizes: Tensor, margin: float
) -> Tensor:
    """How deep each point lies inside each box grown by ``margin`` (0 outside), metres.

    ``points [B, T, 2]``; boxes per step ``centres [B, A, T, 2]``, ``yaws [B, A, T]``,
    ``sizes [B, A, 2]`` as (width, length). Depth = distance to the nearest side of the grown box.
    """

    d = points.unsqueeze(1) - centres  # [B, A, T, 2]
    cos, sin = yaws.cos(), yaws.sin()
    along = d[..., 0] * cos + d[..., 1] * sin  # box length axis
    across = -d[..., 0] * sin + d[..., 1] * cos
    half_l = sizes[..., 1:2] / 2 + margin
    half_w = sizes[..., 0:1] / 2 + margin
    return torch.minimum(half_l - along.abs(), half_w - across.abs()).clamp(min=0)


def collision_loss(
    traj: Tensor,
    agent_traj: Tensor,
    agent_yaw: Tensor,
    agent_size: Tensor,
    valid: Tensor,
    margins: tuple[float, ...] = COLLISION_MARGINS,
    weights: tuple[float, ...] = COLLISION_WEIGHTS,
) -> Tensor:
    """Weighted hinge on waypoints inside GT agents' boxes at the same future step.

    ``traj [B, T, 2]`` planned positions; ``agent_traj [B, A, T, 2]``, ``agent_yaw [B, A, T]``,
    ``agent_size [B, A, 2]`` (w, l) and ``valid [B, A, T]`` for the same T steps. Summed over
    agents, averaged over (sample, step).
    """

    valid = valid.to(traj.dtype)
    total = _zero(traj)
    for margin, weight in zip(margins, weights, strict=True):
        depth = box_penetration(traj, agent_traj, agent_yaw, agent_size, margin) * valid
        total = total + weight * depth.sum(1).mean()
    return total


def polyline_l1_loss(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean point L1 of matched polylines ``[N, P, 2]``, the closer of the two directions."""

    if pred.shape[0] == 0:
        return _zero(pred)
    fwd = (pred - gt).abs().sum(-1).mean(-1)
    rev = (pred - gt.flip(1)).abs().sum(-1).mean(-1)
    return torch.minimum(fwd, rev).mean()


def has_targets(batch: Mapping[str, Any], keys: tuple[str, ...], model: str) -> bool:
    """True when every target key is in the batch, False when none is; a partial set is an error."""

    present = [k for k in keys if k in batch]
    if present and len(present) < len(keys):
        missing = ", ".join(k for k in keys if k not in batch)
        raise KeyError(f"{model}: the batch has some targets but lacks {missing}")
    return bool(present)


def detection_set_loss(
    logits: Tensor,
    code: Tensor,
    gt_boxes: Tensor,
    gt_labels: Tensor,
    matches: list[Match],
    code_weights: tuple[float, ...] = BOX_CODE_WEIGHTS,
) -> Tensor:
    """Class CE over all queries plus box-code L1 on matched ones (DETR3D weights 2 / 0.25)."""

    cls = set_classification_loss(logits, matches, gt_labels)
    pred, gt = gather_matched(code, encode_boxes(gt_boxes), matches)
    return 2.0 * cls + 0.25 * weighted_l1_loss(pred, gt, code_weights)


def plan_collision_loss(traj: Tensor, batch: Mapping[str, Any]) -> Tensor:
    """:func:`collision_loss` of planned waypoints against the batch's GT agent futures.

    Plan step ``t`` and agent future step ``t`` are the same time (both at 2 Hz).
    """

    steps = traj.shape[1]
    valid = (
        batch["agent_mask"].unsqueeze(-1).to(traj.dtype)
        * batch["agent_fut_mask"][:, :, :steps]
        * batch["ego_fut_mask"].unsqueeze(1)
    )
    return collision_loss(
        traj,
        batch["agent_fut_traj"][:, :, :steps],
        batch["agent_fut_yaw"][:, :, :steps],
        batch["gt_boxes"][..., 3:5],
        valid,
    )
