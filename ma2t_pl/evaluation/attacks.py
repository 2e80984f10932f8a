"""The registry of image attacks and the AutoAttack-style ensemble.

Every entry of :data:`ATTACKS` has the signature ``attack(model, batch, budget=None, *, steps,
restarts, objective="total", weights=None, seed=0) -> AttackOutput``; ``budget=None`` is the
evaluation default of the attack's norm for the batch's image shape (:mod:`threat`).

``autoattack`` (Croce & Hein 2020, adapted to regression): APGD on the total loss and on the
planning loss (AutoAttack's 100 iterations, one restart), Square on ``objective`` and PGD on
``objective`` (``steps``, ``restarts`` and ``step_rule`` as the PGD column's); every member's
result is scored on ``objective`` and per sample the perturbation with the highest value wins,
so per sample the ensemble does at least the damage of each member, PGD included. Members use
the same seed. With an l2 budget Square is left out (it is l-inf); with l1 the APGD runs too
(APGD has no l1), leaving PGD.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.schedules import DEFAULT_STEP_RULE, StepRule
from ma2t_pl.evaluation.apgd import APGD_RESTARTS, APGD_STEPS, apgd
from ma2t_pl.evaluation.objectives import ObjectiveName, damage_evaluator
from ma2t_pl.evaluation.selection import Worst
from ma2t_pl.evaluation.square import DEFAULT_QUERIES, square
from ma2t_pl.evaluation.threat import IMAGE_POINT, AttackOutput, clean_images, resolve_budget
from ma2t_pl.evaluation.white_box import (
    DEFAULT_RESTARTS,
    fgsm,
    mifgsm,
    pgd,
    pgd_l1,
    pgd_l2,
    pgd_linf,
)

Attack = Callable[..., AttackOutput]


def _apgd_on(fixed: ObjectiveName) -> Attack:
    def attack(
        model: Any,
        batch: Mapping[str, Any],
        budget: PointBudget | None = None,
        *,
        objective: ObjectiveName = fixed,
        **options: Any,
    ) -> AttackOutput:
        if objective != fixed:
            raise ValueError(f"apgd_{fixed} attacks the {fixed!r} objective, got {objective!r}")
        return apgd(model, batch, budget, objective=fixed, **options)

    attack.__name__ = f"apgd_{fixed}"
    attack.__doc__ = f"APGD on the {fixed!r} objective."
    return attack


apgd_total = _apgd_on("total")
apgd_plan = _apgd_on("plan")


def autoattack(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int | None = None,
    restarts: int = DEFAULT_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
    square_queries: int = DEFAULT_QUERIES,
    step_rule: StepRule = DEFAULT_STEP_RULE,
    apgd_steps: int = APGD_STEPS,
    apgd_restarts: int = APGD_RESTARTS,
) -> AttackOutput:
    """The ensemble; ``steps``/``restarts``/``step_rule`` are the PGD member's, ``apgd_*`` the
    APGD runs', Square runs once."""
    clean = clean_images(dict(batch))
    budget = resolve_budget(budget, clean, None)
    members = []
    if budget.norm in ("linf", "l2"):
        common = {"steps": apgd_steps, "restarts": apgd_restarts, "weights": weights, "seed": seed}
        members += [
            apgd(model, batch, budget, objective="total", **common),
            apgd(model, batch, budget, objective="plan", **common),
        ]
    members.append(
        pgd(
            model,
            batch,
            budget,
            steps=steps,
            restarts=restarts,
            objective=objective,
            weights=weights,
            seed=seed,
            step_rule=step_rule,
        )  # fmt: skip
    )
    if budget.norm == "linf":
        members.append(
            square(
                model,
                batch,
                budget,
                steps=square_queries,
                objective=objective,
                weights=weights,
                seed=seed,
            )
        )
    with attack_mode(model), torch.no_grad():
        evaluate = damage_evaluator(model, batch, objective, weights)
        clean_damage = evaluate(None, False)
        worst = Worst({IMAGE_POINT: torch.zeros_like(clean)}, clean_damage)
        extra = 1
        for member in members:
            noise = {IMAGE_POINT: member.adv_img - clean}
            if member.objective == objective:
                score = type(clean_damage)(member.damage, member.plan_l2)
            else:
                score = evaluate(noise, False)
                extra += 1
            worst.offer(noise, score)
    return AttackOutput(
        adv_img=clean + worst.noise[IMAGE_POINT],
        damage=worst.value,
        clean_damage=clean_damage.value,
        plan_l2=worst.plan_l2,
        objective=objective,
        forwards=sum(m.forwards for m in members) + extra * clean.shape[0],
    )


ATTACKS: dict[str, Attack] = {
    "fgsm": fgsm,
    "mifgsm": mifgsm,
    "pgd_linf": pgd_linf,
    "pgd_l2": pgd_l2,
    "pgd_l1": pgd_l1,
    "apgd_total": apgd_total,
    "apgd_plan": apgd_plan,
    "square": square,
    "autoattack": autoattack,
}


def get_attack(name: str) -> Attack:
    try:
        return ATTACKS[name]
    except KeyError:
        raise KeyError(f"unknown attack {name!r}; known: {', '.join(ATTACKS)}") from None
