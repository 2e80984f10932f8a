"""The traffic-rule query: what the next stop line on the route demands, read from the BEV.

One learned query attends the BEV tokens and is decoded into the rule the line ahead imposes now
(``STOP_RULE_NAMES``: none, red light, stop sign) and how far ahead the line is; the same query
is handed to the planner. InterFuser's traffic-rule query and TransFuser's traffic-light head
do the same job: the plan loss alone is a weak signal for a few red pixels, a supervised rule
head says what to look for. The targets (``batch["stop_rule"]``, ``batch["stop_line"]``) are
the synthetic expansion's labels; a dataroot without them reads as "no line", so on real
nuScenes the head learns that there is none.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import STOP_RULE_NAMES, BEVGrid
from ma2t_pl.models.layers import CrossAttention, mlp


class TrafficRuleHead(nn.Module):
    """``forward(tokens [B, L, D])`` -> the query ``[B, 1, D]``, rule logits ``[B, R]`` and the
    line's distance ahead ``[B]`` in units of the grid's forward reach."""

    def __init__(self, dim: int, grid: BEVGrid) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.attn = CrossAttention(dim)
        self.rule = mlp(dim, dim, len(STOP_RULE_NAMES))
        self.distance = mlp(dim, dim, 1)
        self.reach = grid.y_max

    def forward(self, tokens: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        q = self.attn(self.query.expand(tokens.shape[0], -1, -1), tokens)
        return q, self.rule(q[:, 0]), self.distance(q[:, 0])[:, 0]


RULE_LABEL_KEYS: tuple[str, ...] = ("stop_rule", "stop_line")


def has_rule_labels(batch: Mapping[str, Any]) -> bool:
    """Whether the batch carries the rule head's targets (the loader always writes them; a
    hand-made batch may not, and then the head is not trained on it)."""
    return all(k in batch for k in RULE_LABEL_KEYS)


def traffic_rule_loss(
    logits: Tensor, distance: Tensor, batch: Mapping[str, Any], reach: float
) -> Tensor:
    """Cross-entropy on the rule plus L1 on the line's distance ahead (lidar +y of its
    midpoint over ``reach``) where there is a line."""
    ce = F.cross_entropy(logits, batch["stop_rule"].long())
    line = batch["stop_line"].to(distance.dtype)  # [B, 2, 2], zeros when no line
    present = line.flatten(1).abs().sum(1) > 0
    ahead = line[..., 1].mean(1) / reach
    l1 = ((distance - ahead).abs() * present).sum() / present.sum().clamp(min=1)
    return ce + l1
