"""The model-agnostic adversary: per-point noise budgets, the step rules and the PGD loop."""

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import (
    FEATURE_EPS,
    REFERENCE_IMAGE_EPS,
    PointBudget,
    image_budget_from_paper,
)
from ma2t_pl.adversary.config import AdversaryConfig
from ma2t_pl.adversary.norms import L1, L2, Linf, make_norm, project_l1_ball
from ma2t_pl.adversary.pgd import AttackResult, pgd_attack, projected_ascent
from ma2t_pl.adversary.schedules import STEP_RULES, StepRule, default_steps, step_size

__all__ = [
    "FEATURE_EPS",
    "L1",
    "L2",
    "REFERENCE_IMAGE_EPS",
    "STEP_RULES",
    "AdversaryConfig",
    "AttackResult",
    "Linf",
    "PointBudget",
    "StepRule",
    "attack_mode",
    "default_steps",
    "image_budget_from_paper",
    "make_norm",
    "pgd_attack",
    "project_l1_ball",
    "projected_ascent",
    "step_size",
]
