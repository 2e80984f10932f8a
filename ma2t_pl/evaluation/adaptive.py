"""The paper's adaptive white-box attacks: noise at every injection point, not only the images.

Built on the training adversary (:func:`ma2t_pl.adversary.pgd_attack`) with the matching
:class:`AdversaryConfig`:

- ``module_wise``: every point on the total loss (``objective="total"``);
- ``sub_loss``: each point on the loss of the module it feeds (``"sub_loss"``);
- ``plan_targeted``: every point on the planning loss (``"plan"``).

Budgets: l-inf :data:`ADAPTIVE_FEATURE_EPS` (the paper's 0.2) at every feature point and the
white-box image default (l-inf 8/255) at image points; random start; ``K`` iterations of the
evaluation's step rule at every point (:mod:`ma2t_pl.adversary.schedules`): ``2.5 eps / K`` with ``K = 10`` by
default (Madry et al.), or the paper's protocol, ``eps / K`` with ``K = 5``.
Damage per sample is the total loss for ``module_wise`` and ``sub_loss`` and the planning loss
for ``plan_targeted`` (per-sample evaluation as in :mod:`objectives`). With several restarts the
noise of all points is kept together per sample from the restart with the highest damage.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.config import AdversaryConfig
from ma2t_pl.adversary.pgd import pgd_attack
from ma2t_pl.adversary.schedules import DEFAULT_STEP_RULE, StepRule, default_steps, step_size
from ma2t_pl.evaluation.objectives import damage_evaluator
from ma2t_pl.evaluation.selection import Worst
from ma2t_pl.evaluation.threat import check_counts, clean_images, default_image_budget
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.randomness import seeded

ADAPTIVE_FEATURE_EPS = 0.2
ADAPTIVE_ATTACKS: dict[str, str] = {
    "module_wise": "total",
    "sub_loss": "sub_loss",
    "plan_targeted": "plan",
}


@dataclass
class AdaptiveOutput:
    """The worst noise per sample at every point, its damage and planning L2 ``[B]``."""

    noise: dict[str, Tensor]
    damage: Tensor
    clean_damage: Tensor
    plan_l2: Tensor
    objective: str


def adaptive_config(
    model: EndToEndModel,
    kind: str,
    image_budget: PointBudget,
    feature_eps: float = ADAPTIVE_FEATURE_EPS,
    steps: int | None = None,
    step_rule: StepRule = DEFAULT_STEP_RULE,
) -> AdversaryConfig:
    """The :class:`AdversaryConfig` of adaptive attack ``kind`` on all of ``model``'s points,
    with the step of ``step_rule`` at every point (``steps`` default: the rule's ``K``)."""
    if kind not in ADAPTIVE_ATTACKS:
        raise ValueError(
            f"adaptive attack must be one of {', '.join(ADAPTIVE_ATTACKS)}, got {kind!r}"
        )
    steps = default_steps(step_rule) if steps is None else steps
    points = {}
    for point in model.injection_points:
        if point.kind == "image":
            points[point.name] = PointBudget(
                image_budget.norm,
                image_budget.eps,
                step_size(image_budget.eps, steps, step_rule),
                l1_sparsity=image_budget.l1_sparsity,
            )
        else:
            points[point.name] = PointBudget(
                "linf", feature_eps, step_size(feature_eps, steps, step_rule)
            )
    return AdversaryConfig(points=points, steps=steps, objective=ADAPTIVE_ATTACKS[kind])


def adaptive_attack(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    kind: str,
    *,
    image_budget: PointBudget | None = None,
    feature_eps: float = ADAPTIVE_FEATURE_EPS,
    steps: int | None = None,
    restarts: int = 1,
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
    step_rule: StepRule = DEFAULT_STEP_RULE,
) -> AdaptiveOutput:
    """Run adaptive attack ``kind``; ``weights`` weigh the total loss (None: all ones)."""
    steps = default_steps(step_rule) if steps is None else steps
    check_counts(steps, restarts)
    clean = clean_images(dict(batch))
    budget = image_budget or default_image_budget("linf", clean)
    config = adaptive_config(model, kind, budget, feature_eps, steps, step_rule)
    objective = "plan" if kind == "plan_targeted" else "total"
    with attack_mode(model):
        evaluate = damage_evaluator(model, batch, objective, weights)
        clean_damage = evaluate(None, False)
        worst: Worst | None = None
        for restart in range(restarts):
            with seeded(seed + restart, clean.device):
                noise = pgd_attack(model, batch, config, loss_weights=weights).noise
            damage = evaluate(noise, False)
            if worst is None:
                worst = Worst(noise, damage)
            else:
                worst.offer(noise, damage)
    return AdaptiveOutput(
        noise=worst.noise,
        damage=worst.value,
        clean_damage=clean_damage.value,
        plan_l2=worst.plan_l2,
        objective=objective,
    )
