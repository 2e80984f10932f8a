"""How well a model's lead query reads, from the cameras, the road user that binds the ego.

On the samples whose ``batch["lead"]`` is labelled (``[labelled, present, gap m, speed m/s]``;
the synthetic expansion's), with a lead *in reach* when present and its gap below the grid's
forward reach (what the BEV holds)::

    lead_accuracy  = #{b: (logit_b > 0) = in_reach_b} / #{b labelled}
    lead_gap_mae   = mean over in-reach leads of |outputs["lead_gap"] - gap|     (m)
    lead_speed_mae = mean over in-reach leads of |outputs["lead_speed"] - speed| (m/s)

A model without the query, or data without labels (real nuScenes), reports nothing; no lead in
reach, no MAE.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from ma2t_pl.metrics.inputs import field, same_batch


class LeadMetric(Metric):
    """Presence accuracy and gap / speed errors of the lead query (module docstring).

    Example:
        >>> m = LeadMetric(reach=48.0)
        >>> out = {"lead_logit": torch.tensor([2.0, -1.0, 1.0]),
        ...        "lead_gap": torch.tensor([10.0, 0.0, 5.0]), "lead_speed": torch.tensor([4.0, 0.0, 0.0])}
        >>> lead = torch.tensor([[1.0, 1.0, 12.0, 5.0], [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
        >>> m.update(out, {"lead": lead})
        >>> {k: round(float(v), 2) for k, v in m.compute().items()}
        {'lead_accuracy': 0.67, 'lead_gap_mae': 2.0, 'lead_speed_mae': 1.0}
    """

    higher_is_better = None
    is_differentiable = False
    full_state_update = False

    def __init__(self, reach: float, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.reach = reach
        for name in ("labelled", "correct", "in_reach", "gap_error", "speed_error"):
            self.add_state(name, default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
        if "lead_logit" not in outputs or "lead" not in batch:
            return  # no query, or no labels (module docstring)
        logit = field(outputs, "lead_logit", "outputs", (None,))
        lead = field(batch, "lead", "batch", (None, 4)).to(logit.device, torch.float64)
        same_batch(logit, lead)
        labelled = lead[:, 0] > 0
        seen = labelled & (lead[:, 1] > 0) & (lead[:, 2] < self.reach)
        self.labelled += labelled.sum()
        self.correct += (labelled & ((logit > 0) == seen)).sum()
        self.in_reach += seen.sum()
        gap = field(outputs, "lead_gap", "outputs", (None,)).double()
        speed = field(outputs, "lead_speed", "outputs", (None,)).double()
        self.gap_error += ((gap - lead[:, 2]).abs() * seen).sum()
        self.speed_error += ((speed - lead[:, 3]).abs() * seen).sum()

    def compute(self) -> dict[str, Tensor]:
        if self.labelled == 0:
            return {}
        out = {"lead_accuracy": (self.correct / self.labelled).float()}
        if self.in_reach > 0:
            out["lead_gap_mae"] = (self.gap_error / self.in_reach).float()
            out["lead_speed_mae"] = (self.speed_error / self.in_reach).float()
        return out
