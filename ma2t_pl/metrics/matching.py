"""Greedy centre-distance matching of predicted boxes to ground truth (nuScenes devkit rule).

Predictions are visited by descending score; each takes the nearest still-free ground-truth box of
its own class, and it is a match when that centre distance is below the threshold (strictly, as
``nuscenes.eval.detection.algo.accumulate`` does). Motion, detection and the tracker share it.
"""

from __future__ import annotations

import torch
from torch import Tensor


def greedy_center_match(
    pred_xy: Tensor,
    pred_scores: Tensor,
    pred_labels: Tensor,
    gt_xy: Tensor,
    gt_labels: Tensor,
    threshold: float,
) -> Tensor:
    """Index of the matched ground-truth box for every prediction, ``-1`` where unmatched.

    Args:
        pred_xy: ``[P, 2]`` predicted centres; pred_scores ``[P]``; pred_labels ``[P]``.
        gt_xy: ``[G, 2]`` ground-truth centres; gt_labels ``[G]``.
        threshold: a pair matches when its centre distance is ``< threshold`` metres.

    Example:
        >>> p = torch.tensor([[0.0, 0.0], [0.5, 0.0]])
        >>> greedy_center_match(p, torch.tensor([0.2, 0.9]), torch.tensor([0, 0]),
        ...                     torch.tensor([[0.4, 0.0]]), torch.tensor([0]), 2.0)
        tensor([-1,  0])
    """
    if pred_xy.shape[0] != pred_scores.shape[0] or pred_xy.shape[0] != pred_labels.shape[0]:
        raise ValueError(
            "greedy_center_match: pred_xy, pred_scores and pred_labels differ in length"
        )
    if gt_xy.shape[0] != gt_labels.shape[0]:
        raise ValueError("greedy_center_match: gt_xy and gt_labels differ in length")
    matched = torch.full((pred_xy.shape[0],), -1, dtype=torch.long, device=pred_xy.device)
    if pred_xy.shape[0] == 0 or gt_xy.shape[0] == 0:
        return matched
    dist = torch.cdist(pred_xy.float(), gt_xy.float())
    dist = dist.masked_fill(pred_labels[:, None] != gt_labels[None, :], float("inf"))
    # Only predictions with some candidate in reach need the sequential pass.
    candidates = (dist < threshold).any(dim=1).nonzero().squeeze(1)
    if candidates.numel() == 0:
        return matched
    order = candidates[torch.argsort(pred_scores[candidates], descending=True, stable=True)]
    rows = dist[order].tolist()
    taken: set[int] = set()
    picks: list[int] = []
    for row in rows:
        best, best_d = -1, float("inf")
        for g, d in enumerate(row):
            if d < best_d and g not in taken:
                best, best_d = g, d
        if best_d < threshold:
            taken.add(best)
            picks.append(best)
        else:
            picks.append(-1)
    matched[order] = torch.tensor(picks, dtype=torch.long, device=matched.device)
    return matched
