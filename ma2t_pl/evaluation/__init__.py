"""Robustness evaluation: image attacks (white box, APGD, Square, ensemble), adaptive attacks on
every injection point, and natural corruptions."""

from ma2t_pl.evaluation.adaptive import (
    ADAPTIVE_ATTACKS,
    ADAPTIVE_FEATURE_EPS,
    AdaptiveOutput,
    adaptive_attack,
    adaptive_config,
)
from ma2t_pl.evaluation.attacks import ATTACKS, autoattack, get_attack
from ma2t_pl.evaluation.corruptions import CORRUPTIONS, SEVERITIES, CorruptImages, corrupt
from ma2t_pl.evaluation.objectives import OBJECTIVES, damage_evaluator, plan_l2_per_sample
from ma2t_pl.evaluation.threat import AttackOutput, default_image_budget, default_image_eps

__all__ = [
    "ADAPTIVE_ATTACKS",
    "ADAPTIVE_FEATURE_EPS",
    "ATTACKS",
    "CORRUPTIONS",
    "OBJECTIVES",
    "SEVERITIES",
    "AdaptiveOutput",
    "AttackOutput",
    "CorruptImages",
    "adaptive_attack",
    "adaptive_config",
    "autoattack",
    "corrupt",
    "damage_evaluator",
    "default_image_budget",
    "default_image_eps",
    "get_attack",
    "plan_l2_per_sample",
]
