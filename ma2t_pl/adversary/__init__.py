"""The model-agnostic adversary: per-point noise budgets and the PGD inner maximisation."""

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.config import (
    AdversaryConfig,
    PointBudget,
    default_budgets,
    default_step_size,
    image_budget_from_paper,
)
from ma2t_pl.adversary.norms import L1, L2, Linf, project_l1_ball
from ma2t_pl.adversary.pgd import AttackResult, pgd_attack

__all__ = [
    "L1",
    "L2",
    "AdversaryConfig",
    "AttackResult",
    "Linf",
    "PointBudget",
    "attack_mode",
    "default_budgets",
    "default_step_size",
    "image_budget_from_paper",
    "pgd_attack",
    "project_l1_ball",
]
