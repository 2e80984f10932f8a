"""APGD (Croce & Hein 2020) on the camera images, adapted to regression objectives.

The step-size-free PGD of AutoAttack, per sample: initial step ``eta = 2 eps`` (l-inf, l2), the
first step plain, then momentum ``alpha = 0.75``::

    z       = P(x_k + eta * s(grad f(x_k)))
    x_{k+1} = P(x_k + alpha (z - x_k) + (1 - alpha) (x_k - x_{k-1}))

with ``s`` the norm's unit steepest-ascent direction (sign for l-inf, ``g / ||g||_2`` for l2)
and ``P`` the projection onto the ball followed by clipping to [0, 1]. Checkpoints
``w_j = ceil(p_j N)`` with ``p_0 = 0``, ``p_1 = 0.22``, ``p_{j+1} = p_j + max(p_j - p_{j-1} -
0.03, 0.06)`` (:func:`checkpoints`). At a checkpoint a sample's step is halved and its iterate
set back to its best point (with the gradient there) if (1) fewer than 75% of the steps of the
window ``[w_{j-1}, w_j)`` increased its objective, or (2) its step was not halved at the
previous checkpoint and its best value did not improve since then; at the first checkpoint
there is no previous one, so only (1) applies (as in AutoAttack's code). The best point of each
sample over all iterates and restarts is returned; restarts start at random points of the ball
(the norms' ``random_init``). The objective is a per-sample loss (total or planning), not
AutoAttack's classification margin. l1 would need the sparse APGD of Croce & Hein (2021) and is
not offered.

Iterations: :data:`APGD_STEPS` (100) and one restart by default, AutoAttack's own setting. The
schedule is made for that horizon: at 5 to 50 iterations its first steps of ``2 eps`` bounce
between corners of the ball and the halvings come too late, so on small models it can do less
damage than PGD with Madry's steps and the same iteration count; at 100 iterations
``tests/evaluation/test_apgd_strength.py`` requires it to do at least PGD's damage.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.evaluation.objectives import Damage, Evaluate, ObjectiveName
from ma2t_pl.evaluation.selection import Worst
from ma2t_pl.evaluation.threat import (
    IMAGE_POINT,
    AttackOutput,
    check_counts,
    clean_images,
    clip_to_pixels,
    resolve_budget,
    run_image_attack,
)
from ma2t_pl.randomness import seeded

MOMENTUM = 0.75
RHO = 0.75
INITIAL_STEP = 2.0
APGD_STEPS = 100
APGD_RESTARTS = 1


def checkpoints(steps: int) -> list[int]:
    """The iteration counts ``w_1 < w_2 < ... < steps`` at which APGD checks its step size."""
    fractions = [0.0, 0.22]
    while fractions[-1] < 1.0:
        fractions.append(fractions[-1] + max(fractions[-1] - fractions[-2] - 0.03, 0.06))
    # Round away float noise (0.41 * 100 is 41.00000000000001) before the ceiling.
    points = {math.ceil(round(p * steps, 9)) for p in fractions[1:]}
    return sorted(w for w in points if 0 < w < steps)


def _rows(x: Tensor, like: Tensor) -> Tensor:
    return x.reshape((-1,) + (1,) * (like.dim() - 1))


def apgd_ascent(
    evaluate: Evaluate,
    clean: Tensor,
    budget: PointBudget,
    steps: int,
    restarts: int,
    seed: int,
    clean_damage: Damage,
    start: Tensor | None = None,
) -> tuple[Worst, int]:
    """APGD with restarts; (per-sample worst, number of evaluations). ``start`` fixes restart 0."""
    if budget.norm not in ("linf", "l2"):
        raise ValueError(f"APGD works in the linf or l2 norm, got a PointBudget({budget.norm})")
    direction = budget.make_norm(1.0)  # a unit step: APGD scales it by eta
    checks = set(checkpoints(steps))
    worst = Worst({IMAGE_POINT: torch.zeros_like(clean)}, clean_damage)
    evaluations = 0

    def project(delta: Tensor) -> Tensor:
        return clip_to_pixels(direction.project(delta), clean)

    def value_and_grad(delta: Tensor) -> tuple[Damage, Tensor]:
        delta = delta.detach().requires_grad_(True)
        damage = evaluate({IMAGE_POINT: delta}, True)
        (grad,) = torch.autograd.grad(damage.value.sum(), delta)
        return Damage(damage.value.detach(), damage.plan_l2), grad

    for restart in range(restarts):
        if start is not None and restart == 0:
            x = project(start)
        else:
            with seeded(seed + restart, clean.device):
                x = project(direction.random_init(clean))
        damage, grad = value_and_grad(x)
        evaluations += 1
        worst.offer({IMAGE_POINT: x}, damage)
        best_x, best_f, best_grad = x.clone(), damage.value.clone(), grad.clone()
        history = [damage.value]
        eta = torch.full_like(damage.value, INITIAL_STEP * budget.eps)
        x_prev = x
        last_check = 0
        reduced_last = torch.ones_like(damage.value, dtype=torch.bool)
        best_at_check = best_f.clone()
        for k in range(steps):
            with torch.no_grad():
                a = 1.0 if k == 0 else MOMENTUM
                z = project(x + _rows(eta, x) * direction.step(grad))
                x_new = project(x + a * (z - x) + (1 - a) * (x - x_prev))
            x_prev, x = x, x_new
            damage, grad = value_and_grad(x)
            evaluations += 1
            worst.offer({IMAGE_POINT: x}, damage)
            history.append(damage.value)
            better = damage.value > best_f
            best_x = torch.where(_rows(better, x), x, best_x)
            best_grad = torch.where(_rows(better, grad), grad, best_grad)
            best_f = torch.where(better, damage.value, best_f)
            if k + 1 in checks:
                window = k + 1 - last_check
                increases = sum(
                    (history[i + 1] > history[i]).to(eta.dtype) for i in range(last_check, k + 1)
                )
                oscillating = increases < RHO * window
                stalled = ~reduced_last & (best_f <= best_at_check)
                reduce = oscillating | stalled
                eta = torch.where(reduce, eta / 2, eta)
                x = torch.where(_rows(reduce, x), best_x, x)
                grad = torch.where(_rows(reduce, grad), best_grad, grad)
                reduced_last, best_at_check, last_check = reduce, best_f.clone(), k + 1
    return worst, evaluations


def apgd(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int = APGD_STEPS,
    restarts: int = APGD_RESTARTS,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
) -> AttackOutput:
    """APGD on ``objective`` in the budget's norm (l-inf by default)."""
    check_counts(steps, restarts)
    budget = resolve_budget(budget, clean_images(dict(batch)), None)

    def search(evaluate: Evaluate, clean: Tensor, clean_damage: Damage) -> tuple[Worst, int]:
        return apgd_ascent(evaluate, clean, budget, steps, restarts, seed, clean_damage)

    return run_image_attack(model, batch, objective, weights, search)
