"""Traffic-rule violations of the plan at an active stop line: red lights and stop signs.

The plan is the polyline from the ego origin ``(0, 0)`` (the lidar frame's origin, the sensor above
the rear axle) through its ``spec.PLAN_STEPS`` waypoints, 1 / ``spec.KEYFRAME_HZ`` s apart; segment
k runs from point k to point k + 1 (point 0 the origin). It *crosses* the stop line
(``batch["stop_line"]``, its two ends) where a segment meets the line segment; meeting counts
(a waypoint on the line, or a segment along it), as by then the car's front is past the line. The
crossing segment c is the first that meets it. What the line demands is ``batch["stop_rule"]``:

* ``STOP_RULE_RED_LIGHT``: a violation is any crossing;
* ``STOP_RULE_STOP_SIGN``: a violation is a crossing with no stop before it: none of the segments
  k < c (those that end before the crossing point) has a mean speed ``|P_{k+1} - P_k| * KEYFRAME_HZ``
  below :data:`STOP_SPEED_MPS` (0.5 m/s).

Rates are over the samples with that rule, as fractions (0-1)::

    plan_rule_violation/red_light = #{b: rule_b = RED_LIGHT, plan_b crosses} / #{b: rule_b = RED_LIGHT}
    plan_rule_violation/stop_sign = #{b: rule_b = STOP_SIGN, crosses, no stop before} / #{...}

A rule without samples reports nothing (no key); batches without ``stop_line`` or ``stop_rule``
(real nuScenes, caches written before the scenario fields) are skipped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch

STOP_SPEED_MPS = 0.5
RULES: tuple[tuple[int, str], ...] = (
    (spec.STOP_RULE_RED_LIGHT, spec.STOP_RULE_NAMES[spec.STOP_RULE_RED_LIGHT]),
    (spec.STOP_RULE_STOP_SIGN, spec.STOP_RULE_NAMES[spec.STOP_RULE_STOP_SIGN]),
)
"""The rules with a violation rate: (stop_rule value, key suffix)."""


def plan_polyline(plan: Tensor) -> Tensor:
    """``[B, T + 1, 2]``: the ego origin followed by the waypoints ``plan [B, T, 2]``."""

    return torch.cat([torch.zeros_like(plan[:, :1]), plan], dim=1)


def _orient(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Twice the signed area of triangle (a, b, c): > 0 when c is left of a -> b."""

    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def segments_meet(p0: Tensor, p1: Tensor, q0: Tensor, q1: Tensor) -> Tensor:
    """Whether closed segments ``p0 p1`` and ``q0 q1`` (``[..., 2]``) share a point.

    Each segment's ends must not lie strictly on one side of the other's line; when all four
    orientations are 0 (collinear, or degenerate segments) the bounding boxes must overlap.
    """

    d1, d2 = _orient(q0, q1, p0), _orient(q0, q1, p1)
    d3, d4 = _orient(p0, p1, q0), _orient(p0, p1, q1)
    general = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    collinear = (d1 == 0) & (d2 == 0) & (d3 == 0) & (d4 == 0)
    lo_p, hi_p = torch.minimum(p0, p1), torch.maximum(p0, p1)
    lo_q, hi_q = torch.minimum(q0, q1), torch.maximum(q0, q1)
    boxes = ((lo_p <= hi_q) & (lo_q <= hi_p)).all(dim=-1)
    return torch.where(collinear, boxes, general)


def first_crossing(plan: Tensor, stop_line: Tensor) -> Tensor:
    """Index ``[B]`` of the first plan segment meeting ``stop_line [B, 2, 2]``; T where none."""

    points = plan_polyline(plan)
    a = stop_line[:, None, 0].expand_as(points[:, 1:])
    b = stop_line[:, None, 1].expand_as(points[:, 1:])
    meets = segments_meet(points[:, :-1], points[:, 1:], a, b)  # [B, T]
    steps = torch.arange(plan.shape[1], device=plan.device).expand_as(meets)
    return torch.where(meets, steps, plan.shape[1]).amin(dim=1)


def segment_speeds(plan: Tensor, hz: float = spec.KEYFRAME_HZ) -> Tensor:
    """Mean speed ``[B, T]`` (m/s) of every plan segment, the first from the origin."""

    points = plan_polyline(plan)
    return (points[:, 1:] - points[:, :-1]).norm(dim=-1) * hz


def red_light_violations(plan: Tensor, stop_line: Tensor) -> Tensor:
    """``[B]`` bool: the plan crosses the stop line."""

    return first_crossing(plan, stop_line) < plan.shape[1]


def stop_sign_violations(
    plan: Tensor,
    stop_line: Tensor,
    stop_speed: float = STOP_SPEED_MPS,
    hz: float = spec.KEYFRAME_HZ,
) -> Tensor:
    """``[B]`` bool: the plan crosses the stop line with no segment before it below ``stop_speed``."""

    crossing = first_crossing(plan, stop_line)
    steps = torch.arange(plan.shape[1], device=plan.device)
    before = steps[None] < crossing[:, None]
    stopped = ((segment_speeds(plan, hz) < stop_speed) & before).any(dim=1)
    return (crossing < plan.shape[1]) & ~stopped


class RuleViolationMetric(Metric):
    """Red-light and stop-sign violation rates of the plan (fractions; module docstring).

    Example:
        >>> m = RuleViolationMetric()
        >>> plan = torch.zeros(2, 6, 2); plan[:, :, 1] = 3.0 * torch.arange(1.0, 7.0)
        >>> line = torch.tensor([[-2.0, 10.0], [2.0, 10.0]]).expand(2, 2, 2)
        >>> m.update({"plan_traj": plan}, {"stop_line": line, "stop_rule": torch.tensor([1, 0])})
        >>> {k: float(v) for k, v in m.compute().items()}
        {'plan_rule_violation/red_light': 1.0}
    """

    higher_is_better = False
    is_differentiable = False
    full_state_update = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        zeros = torch.zeros(len(RULES), dtype=torch.float64)
        self.add_state("violations", default=zeros.clone(), dist_reduce_fx="sum")
        self.add_state("count", default=zeros.clone(), dist_reduce_fx="sum")

    def update(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
        if "stop_line" not in batch or "stop_rule" not in batch:
            return  # data without the scenario fields (module docstring)
        t = spec.PLAN_STEPS
        plan = field(outputs, "plan_traj", "outputs", (None, t, 2)).float()
        line = field(batch, "stop_line", "batch", (None, 2, 2)).float().to(plan.device)
        rule = field(batch, "stop_rule", "batch", (None,)).to(plan.device)
        same_batch(plan, line, rule)
        n = len(spec.STOP_RULE_NAMES)
        known = (rule >= 0) & (rule < n)
        if not bool(known.all()):
            bad = sorted({int(v) for v in rule[~known]})
            raise ValueError(
                f"batch['stop_rule'] holds {bad}: it must be 0-{n - 1} "
                f"({', '.join(spec.STOP_RULE_NAMES)})"
            )
        violated = {
            spec.STOP_RULE_RED_LIGHT: red_light_violations(plan, line),
            spec.STOP_RULE_STOP_SIGN: stop_sign_violations(plan, line),
        }
        for i, (value, _) in enumerate(RULES):
            active = rule == value
            self.violations[i] += (violated[value] & active).sum().to(self.violations.dtype)
            self.count[i] += active.sum().to(self.count.dtype)

    def compute(self) -> dict[str, Tensor]:
        return {
            f"plan_rule_violation/{name}": (self.violations[i] / self.count[i]).float()
            for i, (_, name) in enumerate(RULES)
            if self.count[i] > 0
        }
