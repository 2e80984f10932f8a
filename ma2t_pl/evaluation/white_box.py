"""Gradient attacks on the camera images: FGSM, MI-FGSM and PGD in l-inf, l2 and l1.

Every attack perturbs the ``img`` injection point through the model's :class:`NoiseInjector`, so
it works on any :class:`EndToEndModel`; pixels stay in [0, 1] and the perturbation in the budget
(the norms and the exact l1 projection are those of :mod:`ma2t_pl.adversary.norms`). Every
attack keeps per sample the perturbation with the highest objective among all iterates of all
restarts (and the clean image); 5 restarts by default.

Step rules of PGD (:data:`STEP_RULES`), ``K`` steps in a ball of radius ``eps``:

- ``"madry"`` (the default): steps of ``2.5 eps / K``, ``K = 10`` (:data:`MADRY_STEPS`), as
  Madry et al. (2018) evaluate; the iterate can cross the ball and come back.
- ``"paper"``: the MA2T paper's evaluation protocol, ``K = 5`` steps of ``eps / K``
  (:data:`PAPER_STEPS`). Summed, its steps span the ball's radius exactly once, so an ascent that
  turns even once cannot reach the boundary: a plain PGD with more or larger steps beats it.

Training keeps the paper's ``eps / K`` (:func:`ma2t_pl.adversary.config.default_step_size`).

Starts: PGD starts every restart at a random point of the ball (the norms' ``random_init``:
uniform cube for l-inf, uniform direction times uniform radius for l2 and l1). FGSM and MI-FGSM
are defined from the clean image: their first restart starts there and further restarts from
random points (else they would repeat). FGSM is one step of size ``eps``; ``steps`` does not
apply to it. MI-FGSM: ``g <- mu g + grad / ||grad||_1`` per sample (``mu = 1``), step
``eps / steps * sign(g)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import torch
from torch import Tensor

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.norms import Norm, per_sample_norm
from ma2t_pl.evaluation.objectives import Damage, Evaluate, ObjectiveName, damage_evaluator
from ma2t_pl.evaluation.selection import Worst
from ma2t_pl.evaluation.threat import (
    IMAGE_POINT,
    AttackOutput,
    ImageBudget,
    clean_images,
    clip_to_pixels,
)
from ma2t_pl.randomness import seeded

StepRule = Literal["madry", "paper"]
STEP_RULES: tuple[str, ...] = ("madry", "paper")
DEFAULT_STEP_RULE: StepRule = "madry"
MADRY_FACTOR = 2.5
MADRY_STEPS = 10
PAPER_STEPS = 5
DEFAULT_STEPS = PAPER_STEPS
"""The paper's step count (MI-FGSM's default, the sanity checks' and the paper protocol's)."""
DEFAULT_RESTARTS = 5
MIFGSM_MU = 1.0


def check_step_rule(rule: str) -> None:
    if rule not in STEP_RULES:
        raise ValueError(f"step rule must be one of {', '.join(STEP_RULES)}, got {rule!r}")


def default_steps(rule: StepRule = DEFAULT_STEP_RULE) -> int:
    """The step count ``K`` of a step rule's protocol: 10 (Madry et al.) or 5 (the paper)."""
    check_step_rule(rule)
    return MADRY_STEPS if rule == "madry" else PAPER_STEPS


def step_size(eps: float, steps: int, rule: StepRule = DEFAULT_STEP_RULE) -> float:
    """The PGD step of ``rule``: ``2.5 eps / K`` (Madry et al.) or ``eps / K`` (the paper)."""
    check_step_rule(rule)
    return (MADRY_FACTOR if rule == "madry" else 1.0) * eps / steps


def resolve_budget(budget: ImageBudget | None, img: Tensor, norm: str | None) -> ImageBudget:
    """The given budget (checked against an attack's fixed ``norm``) or the default one."""
    if budget is None:
        return ImageBudget.default(norm or "linf", img)
    if norm is not None and budget.norm != norm:
        raise ValueError(f"this attack works in the {norm} norm, got an ImageBudget({budget.norm})")
    return budget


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
    """Steepest-ascent iterations with projection and restarts; (per-sample worst, evaluations).

    The clean image (``clean_damage``) is the first candidate.
    """
    check_counts(steps, restarts)
    worst = Worst({IMAGE_POINT: torch.zeros_like(clean)}, clean_damage)
    evaluations = 0
    for restart in range(restarts):
        if first_from_clean and restart == 0:
            delta = torch.zeros_like(clean)
        else:
            with seeded(seed + restart, clean.device):
                delta = clip_to_pixels(norm.random_init(clean), clean)
        velocity = torch.zeros_like(clean)
        for _ in range(steps):
            delta = delta.detach().requires_grad_(True)
            damage = evaluate({IMAGE_POINT: delta}, True)
            evaluations += 1
            worst.offer({IMAGE_POINT: delta}, damage)
            (grad,) = torch.autograd.grad(damage.value.sum(), delta)
            with torch.no_grad():
                if momentum > 0:
                    l1 = per_sample_norm(grad, 1).clamp(min=1e-12)
                    velocity = momentum * velocity + grad / l1.reshape(-1, *[1] * (grad.dim() - 1))
                    grad = velocity
                delta = clip_to_pixels(norm.project(delta + norm.step(grad)), clean)
        worst.offer({IMAGE_POINT: delta}, evaluate({IMAGE_POINT: delta}, False))
        evaluations += 1
    return worst, evaluations


def check_counts(steps: int, restarts: int) -> None:
    for name, value in (("steps", steps), ("restarts", restarts)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"attack {name} must be an integer >= 1, got {value!r}")


def _run(
    model: Any,
    batch: Mapping[str, Any],
    objective: ObjectiveName,
    weights: Mapping[str, float] | None,
    **ascent: Any,
) -> AttackOutput:
    clean = clean_images(dict(batch))
    size = clean.shape[0]
    with attack_mode(model):
        evaluate = damage_evaluator(model, batch, objective, weights)
        clean_damage = evaluate(None, False)
        worst, evaluations = ascend(evaluate, clean, clean_damage=clean_damage, **ascent)
    return AttackOutput(
        adv_img=clean + worst.noise[IMAGE_POINT],
        damage=worst.value,
        clean_damage=clean_damage.value.detach(),
        plan_l2=worst.plan_l2,
        objective=objective,
        forwards=(evaluations + 1) * size,
    )


def fgsm(
    model: Any,
    batch: Mapping[str, Any],
    budget: ImageBudget | None = None,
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
    img = clean_images(dict(batch))
    budget = resolve_budget(budget, img, "linf")
    norm = budget.make_norm(budget.eps)
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=norm,
        steps=1,
        restarts=restarts,
        seed=seed,
        first_from_clean=True,
    )


def mifgsm(
    model: Any,
    batch: Mapping[str, Any],
    budget: ImageBudget | None = None,
    *,
    steps: int = DEFAULT_STEPS,
    restarts: int = DEFAULT_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
) -> AttackOutput:
    """MI-FGSM (Dong et al. 2018): sign steps on the accumulated l1-normalised gradient."""
    img = clean_images(dict(batch))
    budget = resolve_budget(budget, img, "linf")
    norm = budget.make_norm(budget.eps / steps)
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=norm,
        steps=steps,
        restarts=restarts,
        seed=seed,
        momentum=MIFGSM_MU,
        first_from_clean=True,
    )


def pgd(
    model: Any,
    batch: Mapping[str, Any],
    budget: ImageBudget | None = None,
    *,
    steps: int | None = None,
    restarts: int = DEFAULT_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
    step_rule: StepRule = DEFAULT_STEP_RULE,
) -> AttackOutput:
    """PGD (Madry et al. 2018) in the budget's norm, ``steps`` (default: the rule's ``K``) of
    :func:`step_size`.

    The first restart starts at the clean image, the others at random points: with the paper's
    step ``eps / steps`` a random start cannot reach the corners of the ball that FGSM's one
    full step reaches, so without a clean start PGD could do less damage than FGSM.
    """
    steps = default_steps(step_rule) if steps is None else steps
    check_counts(steps, restarts)
    img = clean_images(dict(batch))
    budget = resolve_budget(budget, img, None)
    norm = budget.make_norm(step_size(budget.eps, steps, step_rule))
    return _run(
        model,
        batch,
        objective,
        weights,
        norm=norm,
        steps=steps,
        restarts=restarts,
        seed=seed,
        first_from_clean=True,
    )


def _pgd_in(norm_name: str, doc: str) -> Any:
    def attack(
        model: Any,
        batch: Mapping[str, Any],
        budget: ImageBudget | None = None,
        *,
        steps: int | None = None,
        restarts: int = DEFAULT_RESTARTS,
        objective: ObjectiveName = "total",
        weights: Mapping[str, float] | None = None,
        seed: int = 0,
        step_rule: StepRule = DEFAULT_STEP_RULE,
    ) -> AttackOutput:
        budget = resolve_budget(budget, clean_images(dict(batch)), norm_name)
        return pgd(
            model,
            batch,
            budget,
            steps=steps,
            restarts=restarts,
            objective=objective,
            weights=weights,
            seed=seed,
            step_rule=step_rule,
        )

    attack.__name__ = f"pgd_{norm_name}"
    attack.__doc__ = doc
    return attack


pgd_linf = _pgd_in("linf", "PGD-linf: sign steps, clamp projection.")
pgd_l2 = _pgd_in("l2", "PGD-l2: normalised-gradient steps, radial projection.")
pgd_l1 = _pgd_in("l1", "PGD-l1: sparse steepest-ascent steps, exact l1-ball projection.")
