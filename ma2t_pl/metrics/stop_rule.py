"""How well a model's traffic-rule head reads the next stop line's rule from the cameras.

Per rule r of ``spec.STOP_RULE_NAMES`` (none, red light, stop sign), the recall of the head's
argmax ``outputs["stop_rule_logits"]`` against ``batch["stop_rule"]``, and the accuracy over
all samples (fractions, 0-1)::

    stop_rule_recall/<r> = #{b: rule_b = r, argmax_b = r} / #{b: rule_b = r}
    stop_rule_accuracy   = #{b: argmax_b = rule_b} / #{b}

A rule without samples reports no recall. A model without the head, or data without the
scenario fields (real nuScenes), reports nothing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch


class StopRuleMetric(Metric):
    """Recall per stop rule and accuracy of the traffic-rule head (module docstring).

    Example:
        >>> m = StopRuleMetric()
        >>> logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0], [1.0, 0.0, 0.0]])
        >>> m.update({"stop_rule_logits": logits}, {"stop_rule": torch.tensor([0, 1, 1])})
        >>> {k: round(float(v), 2) for k, v in m.compute().items()}
        {'stop_rule_accuracy': 0.67, 'stop_rule_recall/none': 1.0, 'stop_rule_recall/red_light': 0.5}
    """

    higher_is_better = True
    is_differentiable = False
    full_state_update = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        zeros = torch.zeros(len(spec.STOP_RULE_NAMES), dtype=torch.float64)
        self.add_state("hits", default=zeros.clone(), dist_reduce_fx="sum")
        self.add_state("count", default=zeros.clone(), dist_reduce_fx="sum")

    def update(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
        if "stop_rule_logits" not in outputs or "stop_rule" not in batch:
            return  # no head, or no labels (module docstring)
        n = len(spec.STOP_RULE_NAMES)
        logits = field(outputs, "stop_rule_logits", "outputs", (None, n))
        rule = field(batch, "stop_rule", "batch", (None,)).to(logits.device)
        same_batch(logits, rule)
        guess = logits.argmax(dim=1)
        for r in range(n):
            active = rule == r
            self.hits[r] += (active & (guess == r)).sum().to(self.hits.dtype)
            self.count[r] += active.sum().to(self.count.dtype)

    def compute(self) -> dict[str, Tensor]:
        total = self.count.sum()
        if total == 0:
            return {}
        out = {"stop_rule_accuracy": (self.hits.sum() / total).float()}
        for r, name in enumerate(spec.STOP_RULE_NAMES):
            if self.count[r] > 0:
                out[f"stop_rule_recall/{name}"] = (self.hits[r] / self.count[r]).float()
        return out
