"""Gradient attacks on the camera images: FGSM, MI-FGSM and PGD in l-inf, l2 and l1.

Every attack perturbs the ``img`` injection point through the model's :class:`NoiseInjector`, so
it works on any :class:`EndToEndModel`; pixels stay in [0, 1] and the perturbation in the budget.
The iterations are the training adversary's loop (:func:`ma2t_pl.adversary.projected_ascent`,
its norms and step rules, :mod:`ma2t_pl.adversary.schedules`) on the per-sample objective of
:mod:`objectives`. Every attack keeps per sample the perturbation with the highest objective
among all iterates of all restarts (and the clean image); 5 restarts by default.

PGD takes ``K`` steps of its step rule: Madry et al.'s ``2.5 eps / K`` with ``K = 10`` by
default, or the MA2T paper's protocol, ``K = 5`` steps of ``eps / K``, which summed span the
ball's radius exactly once, so an ascent that turns even once cannot reach the boundary: a plain
PGD with more or larger steps beats it. Training keeps the paper's ``eps / K``.

Starts: PGD starts every restart at a random point of the ball (the norms' ``random_init``:
uniform cube for l-inf, uniform direction times uniform radius for l2 and l1). FGSM and MI-FGSM
are defined from the clean image: their first restart starts there and further restarts from
random points (else they would repeat). FGSM is one step of size ``eps``; ``steps`` does not
apply to it. MI-FGSM: ``g <- mu g + grad / ||grad||_1`` per sample (``mu = 1``), step
``eps / steps * sign(g)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.norms import Norm
from ma2t_pl.adversary.pgd import Forward, projected_ascent
from ma2t_pl.adversary.schedules import (
    DEFAULT_STEP_RULE,
    PAPER_STEPS,
    StepRule,
    default_steps,
    step_size,
)
from ma2t_pl.evaluation.objectives import Damage, Evaluate, ObjectiveName
from ma2t_pl.evaluation.selection import Worst
from ma2t_pl.evaluation.threat import (
    IMAGE_POINT,
    PIXEL_RANGE,
    AttackOutput,
    check_counts,
    clean_images,
    clip_to_pixels,
    resolve_budget,
    run_image_attack,
)
from ma2t_pl.randomness import seeded

DEFAULT_RESTARTS = 5
MIFGSM_MU = 1.0


def ascend(
    evaluate: Evaluate,
    clean: Tensor,
    norm: Norm,
    steps: int,
    restarts: int,
    seed: int,
    clean_damage: Damage,
    momentum: float = 0.0,
    first_from_clean: bool = False,
) -> tuple[Worst, int]:
    """Projected ascent with restarts; (per-sample worst, evaluations).

    The clean image (``clean_damage``) is the first candidate; every iterate, and the final one
    of every restart, is offered.
    """
    check_counts(steps, restarts)
    worst = Worst({IMAGE_POINT: torch.zeros_like(clean)}, clean_damage)
    evaluations = 0

    def forward(noise: dict[str, Tensor]) -> Forward:
        nonlocal evaluations
        damage = evaluate(noise, True)
        evaluations += 1
        worst.offer(noise, damage)
        return Forward([(damage.value.sum(), [IMAGE_POINT])], noise, {IMAGE_POINT: clean})

    for restart in range(restarts):
        if first_from_clean and restart == 0:
            start = torch.zeros_like(clean)
        else:
            with seeded(seed + restart, clean.device):
                start = clip_to_pixels(norm.random_init(clean), clean)
        final = projected_ascent(
            forward,
            {IMAGE_POINT: start},
            {IMAGE_POINT: norm},
            steps,
            value_ranges={IMAGE_POINT: PIXEL_RANGE},
            momentum=momentum,
        )
        worst.offer(final, evaluate(final, False))
        evaluations += 1
    return worst, evaluations


def _run(
    model: Any,
    batch: Mapping[str, Any],
    objective: ObjectiveName,
    weights: Mapping[str, float] | None,
    **ascent: Any,
) -> AttackOutput:
    def search(evaluate: Evaluate, clean: Tensor, clean_damage: Damage) -> tuple[Worst, int]:
        return ascend(evaluate, clean, clean_damage=clean_damage, **ascent)

    return run_image_attack(model, batch, objective, weights, search)


def fgsm(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int = 1,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
) -> AttackOutput:
    """One ``eps * sign(grad)`` step from the clean image (``steps`` must be 1)."""
    if steps != 1:
        raise ValueError(f"fgsm takes exactly one step, got steps={steps}")
    budget = resolve_budget(budget, clean_images(dict(batch)), "linf")
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=budget.make_norm(budget.eps),
        steps=1,
        restarts=restarts,
        seed=seed,
        first_from_clean=True,
    )


def mifgsm(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int = PAPER_STEPS,
    restarts: int = DEFAULT_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
) -> AttackOutput:
    """MI-FGSM (Dong et al. 2018): sign steps of ``eps / steps`` on the accumulated
    l1-normalised gradient."""
    budget = resolve_budget(budget, clean_images(dict(batch)), "linf")
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=budget.make_norm(budget.eps / steps),
        steps=steps,
        restarts=restarts,
        seed=seed,
        momentum=MIFGSM_MU,
        first_from_clean=True,
    )


def pgd(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int | None = None,
    restarts: int = DEFAULT_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
    step_rule: StepRule = DEFAULT_STEP_RULE,
) -> AttackOutput:
    """PGD (Madry et al. 2018) in the budget's norm, ``steps`` (default: the rule's ``K``) of
    :func:`~ma2t_pl.adversary.schedules.step_size`.

    The first restart starts at the clean image, the others at random points: with the paper's
    step ``eps / steps`` a random start cannot reach the corners of the ball that FGSM's one
    full step reaches, so without a clean start PGD could do less damage than FGSM.
    """
    steps = default_steps(step_rule) if steps is None else steps
    check_counts(steps, restarts)
    budget = resolve_budget(budget, clean_images(dict(batch)), None)
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=budget.make_norm(step_size(budget.eps, steps, step_rule)),
        steps=steps,
        restarts=restarts,
        seed=seed,
        first_from_clean=True,
    )


def _pgd_in(norm_name: str, doc: str) -> Any:
    def attack(
        model: Any, batch: Mapping[str, Any], budget: PointBudget | None = None, **options: Any
    ) -> AttackOutput:
        budget = resolve_budget(budget, clean_images(dict(batch)), norm_name)
        return pgd(model, batch, budget, **options)

    attack.__name__ = f"pgd_{norm_name}"
    attack.__doc__ = doc
    return attack


pgd_linf = _pgd_in("linf", "PGD-linf: sign steps, clamp projection.")
pgd_l2 = _pgd_in("l2", "PGD-l2: normalised-gradient steps, radial projection.")
pgd_l1 = _pgd_in("l1", "PGD-l1: sparse steepest-ascent steps, exact l1-ball projection.")
