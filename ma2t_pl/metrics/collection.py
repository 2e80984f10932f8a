"""The metric set of a model: one :class:`~torchmetrics.MetricCollection` over its tasks.

Every model is judged on detection, tracking, map, motion and planning; occupancy only where the
model predicts it (UniAD-mini, whose ``module_names`` has ``"occ"``; VAD-mini has none). A model
may instead list its tasks in a ``metric_tasks`` attribute. The BEV grid is the model's ``grid``
when it has one.

The planning task also holds the scenario metrics: planning per Bench2Drive ability
(:mod:`~ma2t_pl.metrics.abilities`, ``plan_l2_at_avg/<ability>``, ``plan_col_at_avg/<ability>``)
and the plan's stop-line violations (:mod:`~ma2t_pl.metrics.rules`,
``plan_rule_violation/red_light``, ``.../stop_sign``), and how well a traffic-rule head reads
the rule ahead (:mod:`~ma2t_pl.metrics.stop_rule`, ``stop_rule_accuracy``,
``stop_rule_recall/<rule>``) and a lead query the road user that binds the ego
(:mod:`~ma2t_pl.metrics.lead`, ``lead_accuracy``, ``lead_gap_mae``, ``lead_speed_mae``). They
read the batch's ``ability``, ``stop_line``, ``stop_rule`` and ``lead`` and report nothing on
data without them (real nuScenes).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import nn
from torchmetrics import Metric, MetricCollection

from datamodules import spec
from ma2t_pl.metrics.abilities import AbilityPlanningMetric
from ma2t_pl.metrics.detection import DetectionMAP
from ma2t_pl.metrics.lead import LeadMetric
from ma2t_pl.metrics.map_iou import MapIoU
from ma2t_pl.metrics.motion import MotionMetric
from ma2t_pl.metrics.occupancy import OccupancyIoU
from ma2t_pl.metrics.planning import Convention, PlanningMetric
from ma2t_pl.metrics.rules import RuleViolationMetric
from ma2t_pl.metrics.stop_rule import StopRuleMetric
from ma2t_pl.metrics.tracking import TrackingAMOTA

TASKS: tuple[str, ...] = ("detection", "tracking", "map", "motion", "occupancy", "planning")


def model_tasks(model: nn.Module) -> tuple[str, ...]:
    """The tasks a model is evaluated on (see the module docstring)."""

    declared = getattr(model, "metric_tasks", None)
    if declared is not None:
        return tuple(declared)
    names = tuple(getattr(model, "module_names", ()))
    return tuple(t for t in TASKS if t != "occupancy" or any(n.startswith("occ") for n in names))


def task_metrics(
    tasks: Sequence[str] = TASKS,
    grid: spec.BEVGrid = spec.DEFAULT_BEV_GRID,
    prefix: str | None = None,
    planning_convention: Convention = "at",
) -> MetricCollection:
    """A collection of the metrics of ``tasks``; ``compute()`` gives one flat dict of floats."""

    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        raise ValueError(f"unknown metric tasks {unknown}; known: {', '.join(TASKS)}")
    factories: dict[str, Any] = {
        "detection": DetectionMAP,
        "tracking": TrackingAMOTA,
        "map": MapIoU,
        "motion": MotionMetric,
        "occupancy": lambda: OccupancyIoU(grid),
        "planning": lambda: PlanningMetric(planning_convention),
    }
    metrics: dict[str, Metric] = {t: factories[t]() for t in TASKS if t in tasks}
    if "planning" in metrics:
        metrics["planning_abilities"] = AbilityPlanningMetric(planning_convention)
        metrics["planning_rules"] = RuleViolationMetric()
        metrics["stop_rule_head"] = StopRuleMetric()
        metrics["lead_query"] = LeadMetric(grid.y_max)
    # Compute groups would share states between metrics that merely look alike (detection and
    # tracking store the same rows but must not be merged silently), so they stay off.
    return MetricCollection(metrics, prefix=prefix, compute_groups=False)


def build_metrics(
    model: nn.Module, prefix: str | None = None, planning_convention: Convention = "at"
) -> MetricCollection:
    """The metric collection for ``model`` (its tasks, on its BEV grid)."""

    grid = getattr(model, "grid", spec.DEFAULT_BEV_GRID)
    if not isinstance(grid, spec.BEVGrid):
        grid = spec.DEFAULT_BEV_GRID
    return task_metrics(model_tasks(model), grid, prefix, planning_convention)
