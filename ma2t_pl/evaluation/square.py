"""Square attack (Andriushchenko et al. 2020), l-inf: a black-box random search on the images.

Only objective values are used, never gradients. Start: vertical stripes, every column of every
camera image and channel at ``clean +- eps`` with a random sign. Each query draws, for every
camera image of every sample, one square window of side ``s = round(sqrt(p * H * W))`` (at least
1, at most ``H - 1``) at a uniform position and sets it, per channel, to ``+-eps`` with a random
sign; a sample keeps its candidate only if its objective strictly increases. ``p`` follows the
paper's schedule: ``p_init`` halved at 10, 50, 200, 500, 1000, 2000, 4000, 6000 and 8000 of
10,000 queries, the query index rescaled to the query budget. One query is one forward per
sample; the start counts as a query. Restarts draw new starts and keep the per-sample worst.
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
from ma2t_pl.randomness import generator

DEFAULT_QUERIES = 100
"""Small for CPU runs; the paper's Square uses 5,000 (AutoAttack standard)."""
P_INIT = 0.8
_SCHEDULE = (10, 50, 200, 500, 1000, 2000, 4000, 6000, 8000)


def square_fraction(p_init: float, query: int, queries: int) -> float:
    """The share of an image's pixels a window covers at ``query`` of ``queries``."""
    rescaled = int(query / queries * 10000)
    halvings = sum(rescaled > t for t in _SCHEDULE)
    return p_init / 2**halvings


def _random_sign(shape: tuple[int, ...], gen: torch.Generator, like: Tensor) -> Tensor:
    bits = torch.randint(0, 2, shape, generator=gen, device=like.device)
    return (2 * bits - 1).to(like.dtype)


def square_search(
    evaluate: Evaluate,
    clean: Tensor,
    eps: float,
    queries: int,
    restarts: int,
    seed: int,
    clean_damage: Damage,
    p_init: float = P_INIT,
) -> tuple[Worst, int]:
    """The random search with restarts; (per-sample worst, number of evaluations)."""
    check_counts(queries, restarts)
    b, n, c, h, w = clean.shape
    gen = generator(seed, clean.device)
    rows = torch.arange(h, device=clean.device).reshape(1, 1, 1, h, 1)
    cols = torch.arange(w, device=clean.device).reshape(1, 1, 1, 1, w)
    worst = Worst({IMAGE_POINT: torch.zeros_like(clean)}, clean_damage)
    evaluations = 0
    for _ in range(restarts):
        delta = clip_to_pixels(eps * _random_sign((b, n, c, 1, w), gen, clean), clean)
        current = evaluate({IMAGE_POINT: delta}, False)
        evaluations += 1
        worst.offer({IMAGE_POINT: delta}, current)
        value = current.value
        for query in range(1, queries):
            side = max(round(math.sqrt(square_fraction(p_init, query, queries) * h * w)), 1)
            side = min(side, h - 1, w - 1) if min(h, w) > 1 else 1
            top = torch.randint(
                0, h - side + 1, (b, n, 1, 1, 1), generator=gen, device=clean.device
            )
            left = torch.randint(
                0, w - side + 1, (b, n, 1, 1, 1), generator=gen, device=clean.device
            )
            window = (rows >= top) & (rows < top + side) & (cols >= left) & (cols < left + side)
            signs = eps * _random_sign((b, n, c, 1, 1), gen, clean)
            candidate = clip_to_pixels(torch.where(window, signs, delta), clean)
            damage = evaluate({IMAGE_POINT: candidate}, False)
            evaluations += 1
            worst.offer({IMAGE_POINT: candidate}, damage)
            accept = damage.value > value
            delta = torch.where(accept.reshape(-1, 1, 1, 1, 1), candidate, delta)
            value = torch.where(accept, damage.value, value)
    return worst, evaluations


def square(
    model: Any,
    batch: Mapping[str, Any],
    budget: PointBudget | None = None,
    *,
    steps: int = DEFAULT_QUERIES,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    weights: Mapping[str, float] | None = None,
    seed: int = 0,
) -> AttackOutput:
    """Square in l-inf; ``steps`` is the query budget per restart."""
    budget = resolve_budget(budget, clean_images(dict(batch)), "linf")

    def search(evaluate: Evaluate, clean: Tensor, clean_damage: Damage) -> tuple[Worst, int]:
        return square_search(evaluate, clean, budget.eps, steps, restarts, seed, clean_damage)

    return run_image_attack(model, batch, objective, weights, search, gradients=False)
