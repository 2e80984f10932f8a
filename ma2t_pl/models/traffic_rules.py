"""The traffic-rule and lead queries: what the road ahead demands, read from the BEV.

One learned query attends the BEV tokens and is decoded into the rule the next stop line on the
route imposes now (``STOP_RULE_NAMES``: none, red light, stop sign) and how far ahead the line
is; a second one (``lead=True``) into the road user the ego must follow or brake for: whether
there is one within the grid's forward reach, its free gap along the ego's path and its speed.
Both queries are handed to the planner. InterFuser's traffic-rule query and TransFuser's
traffic-light head do the first job, the lead vehicle of model-based planners (PDM, the IDM)
the second: the plan loss alone is a weak signal for a few red pixels or for which of many
boxes binds the ego, a supervised head says what to look for. The targets
(``batch["stop_rule"]``, ``batch["stop_line"]``, ``batch["lead"]``) are the synthetic
expansion's labels; a dataroot without them reads as "no line" and "lead unlabelled", so on
real nuScenes the rule head learns that there is no line and the lead head is not trained.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from datamodules.spec import STOP_RULE_NAMES, BEVGrid
from ma2t_pl.models.layers import CrossAttention, mlp

LEAD_SPEED_SCALE = 10.0  # m/s: the lead head regresses speed / this
LEAD_MIN_GAP = -5.0  # m: a vehicle cutting in overlaps the ego's corridor (negative free gap)


class TrafficRuleHead(nn.Module):
    """``forward(tokens [B, L, D])`` -> the queries ``[B, 1 + lead, D]`` and the outputs:
    ``stop_rule_logits [B, R]``, ``stop_line_ahead [B]`` (the line's distance ahead over the
    grid's forward reach) and, with ``lead``, ``lead_logit [B]`` (a lead within the reach),
    ``lead_gap [B]`` (m) and ``lead_speed [B]`` (m/s)."""

    def __init__(self, dim: int, grid: BEVGrid, lead: bool = True) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 2 if lead else 1, dim) * 0.02)
        self.attn = CrossAttention(dim)
        self.rule = mlp(dim, dim, len(STOP_RULE_NAMES))
        self.distance = mlp(dim, dim, 1)
        self.lead = mlp(dim, dim, 3) if lead else None
        self.reach = grid.y_max

    def forward(self, tokens: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        q = self.attn(self.query.expand(tokens.shape[0], -1, -1), tokens)
        out = {
            "stop_rule_logits": self.rule(q[:, 0]),
            "stop_line_ahead": self.distance(q[:, 0])[:, 0],
        }
        if self.lead is not None:
            logit, gap, speed = self.lead(q[:, 1]).unbind(-1)
            # regressed in units of the reach and of LEAD_SPEED_SCALE, given in m and m/s
            out.update(
                lead_logit=logit, lead_gap=gap * self.reach, lead_speed=speed * LEAD_SPEED_SCALE
            )
        return q, out


RULE_LABEL_KEYS: tuple[str, ...] = ("stop_rule", "stop_line")


def has_rule_labels(batch: Mapping[str, Any]) -> bool:
    """Whether the batch carries the rule head's targets (the loader always writes them; a
    hand-made batch may not, and then the head is not trained on it)."""
    return all(k in batch for k in RULE_LABEL_KEYS)


def traffic_rule_loss(out: Mapping[str, Tensor], batch: Mapping[str, Any], reach: float) -> Tensor:
    """Cross-entropy on the rule plus L1 on the line's distance ahead (lidar +y of its
    midpoint over ``reach``) where there is a line; plus :func:`lead_loss` where the head has
    a lead query and the batch its labels."""
    distance = out["stop_line_ahead"]
    ce = F.cross_entropy(out["stop_rule_logits"], batch["stop_rule"].long())
    line = batch["stop_line"].to(distance.dtype)  # [B, 2, 2], zeros when no line
    present = line.flatten(1).abs().sum(1) > 0
    ahead = line[..., 1].mean(1) / reach
    l1 = ((distance - ahead).abs() * present).sum() / present.sum().clamp(min=1)
    loss = ce + l1
    if "lead_logit" in out and "lead" in batch:
        loss = loss + lead_loss(out, batch["lead"], reach)
    return loss


def lead_loss(out: Mapping[str, Tensor], lead: Tensor, reach: float) -> Tensor:
    """On the labelled samples of ``lead`` ``[B, 4]`` (labelled, present, gap m, speed m/s):
    binary cross-entropy on a lead within ``reach`` (one farther is beyond the BEV), plus L1
    on its gap over ``reach`` and its speed over ``LEAD_SPEED_SCALE`` where there is one
    (``out``'s ``lead_gap`` and ``lead_speed`` in m and m/s)."""
    logit = out["lead_logit"]
    lead = lead.to(logit.dtype)
    labelled = lead[:, 0] > 0
    seen = labelled & (lead[:, 1] > 0) & (lead[:, 2] < reach)
    bce = F.binary_cross_entropy_with_logits(logit, seen.to(logit.dtype), reduction="none")
    bce = (bce * labelled).sum() / labelled.sum().clamp(min=1)
    gap = (out["lead_gap"] - lead[:, 2].clamp(LEAD_MIN_GAP, reach)) / reach
    speed = (out["lead_speed"] - lead[:, 3]) / LEAD_SPEED_SCALE
    l1 = gap.abs() + speed.abs()
    return bce + (l1 * seen).sum() / seen.sum().clamp(min=1)
