"""The per-attack numbers next to the task metrics: damage, forwards, seconds, planning L2.

A torchmetrics :class:`Metric`, so under DDP every sum and the per-sample planning L2 are
reduced across ranks at ``compute``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from ma2t_pl.evaluation.perturb import Perturbed


class AttackStats(Metric):
    """Sums of an attack's damage, the clean damage, and every sample's planning L2."""

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        self.add_state("damage", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("clean_damage", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("attacked", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("samples", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("forwards", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("seconds", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("plan_l2", [], dist_reduce_fx="cat")

    def update(  # type: ignore[override]
        self, perturbed: Perturbed, plan_l2: Tensor, seconds: float
    ) -> None:
        if perturbed.damage is not None and perturbed.clean_damage is not None:
            self.damage += perturbed.damage.detach().double().sum()
            self.clean_damage += perturbed.clean_damage.detach().double().sum()
            self.attacked += perturbed.damage.numel()
        self.samples += plan_l2.numel()
        self.forwards += perturbed.forwards
        self.seconds += seconds
        self.plan_l2.append(plan_l2.detach().float())

    def compute(self) -> dict[str, Any]:
        plan = self.plan_l2
        if isinstance(plan, list):
            plan = torch.cat(plan) if plan else torch.zeros(0)
        attacked = float(self.attacked)
        return {
            "damage": float(self.damage) / attacked if attacked else None,
            "clean_damage": float(self.clean_damage) / attacked if attacked else None,
            "samples": int(self.samples),
            "forwards": int(self.forwards),
            "plan_l2_per_sample": [float(v) for v in plan.cpu()],
            "seconds": round(float(self.seconds), 3),
        }
