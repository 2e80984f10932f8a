"""Open-loop planning per Bench2Drive ability: L2 and collision rate of the samples a scenario decides.

Samples are grouped by ``batch["ability"]`` (an index into ``spec.ABILITIES``; ``spec.ABILITY_NONE``
is free driving, the group ``free``). Within group g the numbers are :class:`PlanningMetric`'s over
the group's samples only, per future step k (mask m = ``ego_fut_mask``, collision c as there)::

    L2_k(g)  = sum_{b in g} m_bk ||p_bk - e_bk|| / sum_{b in g} m_bk
    col_k(g) = sum_{b in g} m_bk c_bk / sum_{b in g} m_bk

and, as ``PlanningMetric`` reports them, the 1 / 2 / 3 s average of the chosen convention
(``"at"``, UniAD's, by default): ``plan_l2_at_avg/<group>`` (m) and ``plan_col_at_avg/<group>``
(a fraction, 0-1), group in :data:`GROUPS` (``plan_l2_upto_avg/<group>`` likewise for ``"upto"``).

A group with no samples reports nothing (no key, neither 0 nor NaN), nor does a value whose
samples have no target at a step it needs. Batches without ``ability`` (real nuScenes, caches
written before the scenario fields) are skipped, so such an evaluation reports nothing here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch
from ma2t_pl.metrics.planning import (
    Convention,
    PlanningMetric,
    plan_step_errors,
    planning_summary,
)

FREE = "free"
GROUPS: tuple[str, ...] = (*spec.ABILITIES, FREE)
"""Group names in state order: the abilities by index, then free driving."""


def ability_groups(ability: Tensor) -> Tensor:
    """The :data:`GROUPS` index ``[B]`` of each sample's ``ability`` (``ABILITY_NONE`` -> free)."""

    n = len(spec.ABILITIES)
    known = (ability == spec.ABILITY_NONE) | ((ability >= 0) & (ability < n))
    if not bool(known.all()):
        bad = sorted({int(v) for v in ability[~known]})
        raise ValueError(
            f"batch['ability'] holds {bad}: it must index spec.ABILITIES (0-{n - 1}) "
            f"or be ABILITY_NONE ({spec.ABILITY_NONE})"
        )
    return torch.where(ability == spec.ABILITY_NONE, n, ability).long()


def group_summary(
    l2_sum: Tensor, collision_sum: Tensor, count: Tensor, convention: Convention = "at"
) -> dict[str, Tensor]:
    """``plan_{l2,col}_<conv>_avg/<group>`` from per-group, per-step sums ``[G, T]``; finite only."""

    out: dict[str, Tensor] = {}
    for g, name in enumerate(GROUPS):
        if not bool(count[g].any()):
            continue
        summary = planning_summary(l2_sum[g], collision_sum[g], count[g], convention)
        for key, value in summary.items():
            if key.endswith("_avg") and math.isfinite(float(value)):
                out[f"{key}/{name}"] = value
    return out


class AbilityPlanningMetric(PlanningMetric):
    """Planning L2 (m) and collision rate averaged over 1 / 2 / 3 s, per ability (module doc).

    Example:
        >>> m = AbilityPlanningMetric()
        >>> plan = torch.zeros(2, 6, 2); gt = plan.clone(); gt[0, :, 0] = 1.0
        >>> batch = {"ego_fut_traj": gt, "ego_fut_mask": torch.ones(2, 6),
        ...          "ability": torch.tensor([4, -1]),
        ...          "gt_boxes": torch.zeros(2, 0, 9), "agent_mask": torch.zeros(2, 0, dtype=bool),
        ...          "agent_fut_traj": torch.zeros(2, 0, 12, 2), "agent_fut_yaw": torch.zeros(2, 0, 12),
        ...          "agent_fut_mask": torch.zeros(2, 0, 12)}
        >>> m.update({"plan_traj": plan}, batch)
        >>> {k: float(v) for k, v in m.compute().items() if k.startswith("plan_l2")}
        {'plan_l2_at_avg/traffic_signs': 1.0, 'plan_l2_at_avg/free': 0.0}
    """

    def state_shape(self) -> tuple[int, ...]:
        return (len(GROUPS),)

    def update(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
        if "ability" not in batch:
            return  # data without the scenario fields (module docstring)
        ability = field(batch, "ability", "batch", (None,))
        l2, hits, mask = plan_step_errors(outputs, batch)
        same_batch(ability, l2)
        group = ability_groups(ability.to(l2.device))
        dtype = self.l2_sum.dtype
        self.l2_sum.index_add_(0, group, torch.where(mask, l2, 0.0).to(dtype))
        self.collision_sum.index_add_(0, group, (hits & mask).to(dtype))
        self.count.index_add_(0, group, mask.to(dtype))

    def compute(self) -> dict[str, Tensor]:
        out = group_summary(self.l2_sum, self.collision_sum, self.count, self.convention)
        return {k: v.float() for k, v in out.items()}
