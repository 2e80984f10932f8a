"""Task metrics as torchmetrics ``Metric`` s; each ``compute()`` returns a dict of named floats."""

from ma2t_pl.metrics.abilities import AbilityPlanningMetric
from ma2t_pl.metrics.collection import TASKS, build_metrics, model_tasks, task_metrics
from ma2t_pl.metrics.detection import DetectionMAP
from ma2t_pl.metrics.map_iou import MapIoU
from ma2t_pl.metrics.motion import MotionMetric
from ma2t_pl.metrics.occupancy import OccupancyIoU
from ma2t_pl.metrics.planning import PlanningMetric
from ma2t_pl.metrics.rules import RuleViolationMetric
from ma2t_pl.metrics.tracking import GreedyTracker, TrackingAMOTA

__all__ = [
    "TASKS",
    "AbilityPlanningMetric",
    "DetectionMAP",
    "GreedyTracker",
    "MapIoU",
    "MotionMetric",
    "OccupancyIoU",
    "PlanningMetric",
    "RuleViolationMetric",
    "TrackingAMOTA",
    "build_metrics",
    "model_tasks",
    "task_metrics",
]
