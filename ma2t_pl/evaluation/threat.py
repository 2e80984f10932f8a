"""The image threat model of the evaluation attacks and what every evaluation attack returns.

Budget mapping. All image budgets are :class:`~ma2t_pl.adversary.PointBudget` in our [0, 1]
pixels and apply per sample to the whole ``img`` tensor ``[N, 3, H, W]`` (all six cameras
together).

- The paper's l-inf 0.2 is in its models' pipeline units (0-255 pixels normalised with std 1),
  so it is ``0.2 / 255`` here (:func:`ma2t_pl.adversary.image_budget_from_paper`); its l1 and l2
  budgets (240 and 288,000) are derived from that l-inf and the nuScenes image size and have no
  meaningful counterpart at our image size.
- Our training configs use l-inf 8/255 (the public MA2T code); the evaluation default is the same
  (:data:`~ma2t_pl.adversary.REFERENCE_IMAGE_EPS`), so evaluation attacks the budget the robust
  models were trained for.
- The l2 and l1 defaults are the common CIFAR-10 budgets (l2 0.5, l1 12 on ``n = 3072`` pixel
  values) scaled to ``n`` pixel values by ``sqrt(n / 3072)`` and ``n / 3072``: the scaling that
  keeps the per-coordinate size of a perturbation spread over all coordinates. For
  ``6 x 3 x 72 x 128`` images (``n = 165,888``) that is l2 3.67 and l1 648
  (:func:`default_image_eps`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import REFERENCE_IMAGE_EPS, PointBudget
from ma2t_pl.adversary.norms import NORM_NAMES, NormName
from ma2t_pl.adversary.pgd import clip_to_range
from ma2t_pl.evaluation.objectives import Damage, Evaluate, ObjectiveName, damage_evaluator
from ma2t_pl.evaluation.selection import Worst

IMAGE_POINT = "img"
"""The injection point every image attack perturbs (both mini models declare it)."""
PIXEL_RANGE = (0.0, 1.0)
CIFAR_PIXEL_VALUES = 3 * 32 * 32
CIFAR_L2_EPS = 0.5
CIFAR_L1_EPS = 12.0


def default_image_eps(norm: NormName, image_shape: tuple[int, ...]) -> float:
    """The evaluation budget of ``norm`` for one sample's images of shape ``[N, 3, H, W]``."""
    if norm not in NORM_NAMES:
        raise ValueError(f"image budget norm must be one of {', '.join(NORM_NAMES)}, got {norm!r}")
    ratio = math.prod(image_shape) / CIFAR_PIXEL_VALUES
    if norm == "linf":
        return REFERENCE_IMAGE_EPS
    if norm == "l2":
        return CIFAR_L2_EPS * math.sqrt(ratio)
    return CIFAR_L1_EPS * ratio


def parse_eps(text: str) -> float:
    """A budget written as a number (``0.0314``, ``3.67``) or a fraction (``8/255``), > 0."""
    num, slash, den = str(text).partition("/")
    try:
        value = float(num) / float(den) if slash else float(num)
    except (ValueError, ZeroDivisionError):
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"a budget must be a number > 0 or a fraction like 8/255, got {text!r}")
    return value


def default_image_budget(norm: NormName, img: Tensor) -> PointBudget:
    """The evaluation default of ``norm`` for a batch of images ``[B, N, 3, H, W]``."""
    return PointBudget(norm, default_image_eps(norm, tuple(img.shape[1:])))


def resolve_budget(budget: PointBudget | None, img: Tensor, norm: str | None) -> PointBudget:
    """The given budget (checked against an attack's fixed ``norm``) or the default one."""
    if budget is None:
        return default_image_budget(norm or "linf", img)
    if norm is not None and budget.norm != norm:
        raise ValueError(f"this attack works in the {norm} norm, got a PointBudget({budget.norm})")
    return budget


def check_counts(steps: int, restarts: int) -> None:
    for name, value in (("steps", steps), ("restarts", restarts)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"attack {name} must be an integer >= 1, got {value!r}")


@dataclass
class AttackOutput:
    """The worst image perturbation found per sample and what it does.

    ``damage`` is the attack objective per sample at ``adv_img`` (never below ``clean_damage``:
    the clean image counts as a candidate), ``plan_l2`` the planning L2 per sample there,
    ``forwards`` the number of per-sample model forwards the attack spent.
    """

    adv_img: Tensor
    damage: Tensor
    clean_damage: Tensor
    plan_l2: Tensor
    objective: str
    forwards: int


Search = Callable[[Evaluate, Tensor, Damage], tuple[Worst, int]]
"""``search(evaluate, clean images, clean damage) -> (per-sample worst, evaluations)``."""


def run_image_attack(
    model: Any,
    batch: Mapping[str, Any],
    objective: ObjectiveName,
    weights: Mapping[str, float] | None,
    search: Search,
    gradients: bool = True,
) -> AttackOutput:
    """Run ``search`` on the images in attack mode, the clean images its first candidate.

    ``gradients=False`` runs it under ``no_grad`` (a query-only search).
    """
    clean = clean_images(dict(batch))
    with attack_mode(model), torch.set_grad_enabled(gradients):
        evaluate = damage_evaluator(model, batch, objective, weights)
        clean_damage = evaluate(None, False)
        worst, evaluations = search(evaluate, clean, clean_damage)
    return AttackOutput(
        adv_img=clean + worst.noise[IMAGE_POINT],
        damage=worst.value,
        clean_damage=clean_damage.value.detach(),
        plan_l2=worst.plan_l2,
        objective=objective,
        forwards=(evaluations + 1) * clean.shape[0],
    )


def clip_to_pixels(delta: Tensor, clean: Tensor) -> Tensor:
    """Keep ``clean + delta`` in [0, 1]; shrinks every coordinate, so no norm grows."""
    return clip_to_range(delta, clean, PIXEL_RANGE)


def clean_images(batch: dict | object) -> Tensor:
    img = batch.get("img") if isinstance(batch, dict) else None
    if not isinstance(img, Tensor) or img.dim() != 5:
        raise ValueError("the batch needs 'img' as a tensor [B, N, 3, H, W] of pixels in [0, 1]")
    return img
