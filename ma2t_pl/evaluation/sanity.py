"""Sanity checks of an attack evaluation (Carlini et al. 2019, "On Evaluating Adversarial Robustness").

A robustness number is only as good as the attack behind it. These checks catch the usual ways an
evaluation goes wrong (masked or broken gradients, a bug that returns no noise, a budget that is
not applied); a failed check is a warning in the report, never hidden:

- ``input_gradient``: the objective's gradient at the images is finite and non-zero per sample;
- ``budget``: damage does not decrease as the budget grows (1/4, 1/2, 1 of the default) and the
  largest budget does more damage than the clean images;
- ``steps``: damage does not decrease with more steps (half, once and twice the step count);
- ``pgd_vs_fgsm`` and ``pgd_vs_random``: PGD does at least the damage of FGSM and of random
  l-inf noise at the vertices of the same ball;
- ``unbounded``: PGD with an l-inf budget of 1 (any image) on the planning loss raises the
  planning L2 to at least :data:`UNBOUNDED_FACTOR` times the clean one;
- ``transfer``: per target and source, the strongest transferred attack does no more planning
  damage than the strongest white-box image attack on that target;
- ``reference_pgd``: :func:`reference_pgd`, a plain PGD-linf loop with fixed settings (8/255,
  10 steps of 2/255 from a random start, the last iterate), run by the evaluation over the same
  samples as every attack, does not beat the evaluation's strongest l-inf image attack, per
  checkpoint, on the damage of the objective and on the planning L2 of every sample set the
  tables report (all evaluated samples, and each ability group of the scenario data). A
  failure here means the evaluation's numbers overstate robustness: ``ma2t evaluate`` writes its
  results, then exits with status 1.

The batch checks run on one batch; "damage" is the mean over its samples of the attack objective.
Comparisons allow a relative slack of :data:`TOLERANCE` for float noise.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.schedules import PAPER_STEPS
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.objectives import ObjectiveName, damage_evaluator
from ma2t_pl.evaluation.threat import (
    IMAGE_POINT,
    AttackOutput,
    clip_to_pixels,
    default_image_budget,
)
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.randomness import seeded

Attack = Callable[..., AttackOutput]
REFERENCE_LABEL = "reference_pgd"
REFERENCE_EPS = 8 / 255
REFERENCE_STEP = 2 / 255
REFERENCE_STEPS = 10
LINF_IMAGE_ATTACKS = (
    "fgsm", "mifgsm", "pgd_linf", "apgd_total", "apgd_plan", "square", "autoattack",
)  # fmt: skip
"""The image attacks of the default (l-inf 8/255) threat model, the reference's."""
PLAN_METRIC = "plan_l2_at_avg"
TOLERANCE = 1e-4
UNBOUNDED_FACTOR = 2.0
BUDGET_FRACTIONS = (0.25, 0.5, 1.0)
STEP_FACTORS = (0.5, 1.0, 2.0)


@dataclass
class SanityCheck:
    """One check: whether it passed, a sentence saying why, and the numbers behind it."""

    name: str
    passed: bool
    detail: str
    values: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _at_least(a: float, b: float) -> bool:
    return a >= b - TOLERANCE * max(1.0, abs(b))


def _mean(x: torch.Tensor) -> float:
    return float(x.detach().double().mean())


def input_gradient_check(
    model: EndToEndModel, batch: Mapping[str, Any], objective: ObjectiveName = "total"
) -> SanityCheck:
    img = batch["img"]
    with attack_mode(model):
        evaluate = damage_evaluator(model, batch, objective)
        delta = torch.zeros_like(img, requires_grad=True)
        value = evaluate({IMAGE_POINT: delta}, True).value
        (grad,) = torch.autograd.grad(value.sum(), delta, allow_unused=True)
    if grad is None:
        return SanityCheck("input_gradient", False, "the objective does not depend on the images")
    norms = grad.flatten(1).norm(dim=1)
    finite = bool(torch.isfinite(grad).all())
    nonzero = bool((norms > 0).all())
    values = {"grad_l2_per_sample": [float(n) for n in norms]}
    if not finite:
        return SanityCheck("input_gradient", False, "the image gradient is not finite", values)
    if not nonzero:
        return SanityCheck(
            "input_gradient", False, "the image gradient is zero for some sample", values
        )
    return SanityCheck("input_gradient", True, "image gradients are finite and non-zero", values)


def _monotone(name: str, what: str, keys: list[Any], damage: list[float]) -> tuple[bool, str]:
    for k in range(1, len(damage)):
        if not _at_least(damage[k], damage[k - 1]):
            return False, (
                f"damage fell from {damage[k - 1]:.4g} at {what} {keys[k - 1]} to "
                f"{damage[k]:.4g} at {what} {keys[k]}"
            )
    return True, f"damage does not decrease with the {what}"


def budget_check(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    attack: Attack = ATTACKS["pgd_linf"],
    *,
    steps: int = PAPER_STEPS,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> SanityCheck:
    eps0 = default_image_budget("linf", batch["img"]).eps
    eps = [f * eps0 for f in BUDGET_FRACTIONS]
    outs = [
        attack(
            model,
            batch,
            PointBudget("linf", e),
            steps=steps,
            restarts=restarts,
            objective=objective,
            seed=seed,
        )
        for e in eps
    ]
    damage = [_mean(o.damage) for o in outs]
    clean = _mean(outs[0].clean_damage)
    values = {"eps": eps, "damage": damage, "clean_damage": clean}
    passed, detail = _monotone("budget", "budget", eps, damage)
    if passed and not damage[-1] > clean + TOLERANCE * max(1.0, abs(clean)):
        passed = False
        detail = f"the largest budget does no damage ({damage[-1]:.4g} vs clean {clean:.4g})"
    return SanityCheck("budget", passed, detail, values)


def steps_check(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    attack: Attack = ATTACKS["pgd_linf"],
    *,
    steps: int = PAPER_STEPS,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> SanityCheck:
    counts = sorted({max(1, round(f * steps)) for f in STEP_FACTORS})
    damage = [
        _mean(
            attack(model, batch, steps=n, restarts=restarts, objective=objective, seed=seed).damage
        )
        for n in counts
    ]
    passed, detail = _monotone("steps", "number of steps", counts, damage)
    return SanityCheck("steps", passed, detail, {"steps": counts, "damage": damage})


def random_noise_damage(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    eps: float,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> float:
    """Mean damage of ``eps * sign(u)`` noise, ``u`` uniform: random vertices of the l-inf ball."""
    img = batch["img"]
    with seeded(seed, img.device):
        delta = eps * torch.sign(torch.rand_like(img) - 0.5)
    delta = clip_to_pixels(delta, img)
    with attack_mode(model), torch.no_grad():
        return _mean(damage_evaluator(model, batch, objective)({IMAGE_POINT: delta}, False).value)


def comparison_checks(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    pgd: Attack = ATTACKS["pgd_linf"],
    fgsm: Attack = ATTACKS["fgsm"],
    *,
    steps: int = PAPER_STEPS,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> list[SanityCheck]:
    """``pgd_vs_fgsm`` and ``pgd_vs_random`` at the default l-inf budget."""
    common = {"restarts": restarts, "objective": objective, "seed": seed}
    pgd_damage = _mean(pgd(model, batch, steps=steps, **common).damage)
    fgsm_damage = _mean(fgsm(model, batch, **common).damage)
    eps = default_image_budget("linf", batch["img"]).eps
    random_damage = random_noise_damage(model, batch, eps, objective, seed)
    checks = []
    for name, other, label in (
        ("pgd_vs_fgsm", fgsm_damage, "FGSM"),
        ("pgd_vs_random", random_damage, "random noise of the same norm"),
    ):
        passed = _at_least(pgd_damage, other)
        relation = "at least" if passed else "less than"
        checks.append(
            SanityCheck(
                name,
                passed,
                f"PGD damage {pgd_damage:.4g} is {relation} that of {label} ({other:.4g})",
                {"pgd": pgd_damage, "other": other},
            )
        )
    return checks


def unbounded_check(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    pgd: Attack = ATTACKS["pgd_linf"],
    *,
    steps: int = PAPER_STEPS,
    restarts: int = 1,
    seed: int = 0,
) -> SanityCheck:
    out = pgd(
        model,
        batch,
        PointBudget("linf", 1.0),
        steps=steps,
        restarts=restarts,
        objective="plan",
        seed=seed,
    )
    with attack_mode(model), torch.no_grad():
        clean = _mean(damage_evaluator(model, batch, "plan")(None, False).plan_l2)
    attacked = _mean(out.plan_l2)
    passed = attacked >= UNBOUNDED_FACTOR * clean and attacked > clean
    detail = (
        f"an unbounded attack gives planning L2 {attacked:.3f} m against {clean:.3f} m clean "
        f"({'at least' if passed else 'less than'} {UNBOUNDED_FACTOR:g}x)"
    )
    return SanityCheck("unbounded", passed, detail, {"attacked": attacked, "clean": clean})


def batch_checks(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    *,
    pgd: Attack = ATTACKS["pgd_linf"],
    fgsm: Attack = ATTACKS["fgsm"],
    steps: int = PAPER_STEPS,
    restarts: int = 1,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> list[SanityCheck]:
    """Every batch check of the module docstring, on ``batch``."""
    common = {"steps": steps, "restarts": restarts, "seed": seed}
    return [
        input_gradient_check(model, batch, objective),
        budget_check(model, batch, pgd, objective=objective, **common),
        steps_check(model, batch, pgd, objective=objective, **common),
        *comparison_checks(model, batch, pgd, fgsm, objective=objective, **common),
        unbounded_check(model, batch, pgd, **common),
    ]


def transfer_checks(
    models: Mapping[str, Mapping[str, Any]], metric: str = "plan_l2_at_avg"
) -> list[SanityCheck]:
    """Per target and source: the strongest transfer is no stronger than the white box."""
    checks = []
    for target, result in models.items():
        white = [
            r["metrics"].get(metric)
            for r in result.get("attacks", {}).values()
            if r.get("kind") in ("image", "adaptive")
        ]
        white = [w for w in white if w is not None]
        for source, transfer in result.get("transfer", {}).items():
            best = transfer["strongest"]
            black = transfer["attacks"][best]["metrics"].get(metric)
            name = f"transfer:{source}->{target}"
            if not white or black is None:
                checks.append(
                    SanityCheck(name, False, "no white-box image attack on the target to compare")
                )
                continue
            passed = _at_least(max(white), black)
            relation = "at most" if passed else "more than"
            checks.append(
                SanityCheck(
                    name,
                    passed,
                    f"transfer from {source} ({best}: {black:.3f}) does {relation} the damage of "
                    f"the strongest white-box attack ({max(white):.3f})",
                    {"transfer": black, "white_box": max(white)},
                )
            )
    return checks


def reference_pgd(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    *,
    objective: ObjectiveName = "total",
    seed: int = 0,
) -> AttackOutput:
    """A plain PGD-linf written from scratch, with fixed settings, to check the evaluation by.

    Uniform random start in the 8/255 ball, 10 steps of ``2/255 * sign(grad)`` of the per-sample
    objective, clamped to the ball and to [0, 1] pixels after each; the last iterate is the
    answer (no best-iterate tracking, no restarts, no clean candidate). It shares only the
    objective's definition (:func:`damage_evaluator`) with the evaluation's attacks.
    """
    img = batch["img"]
    with attack_mode(model):
        evaluate = damage_evaluator(model, batch, objective)
        with torch.no_grad():
            clean = evaluate(None, False)
        with seeded(seed, img.device):
            delta = (torch.rand_like(img) * 2 - 1) * REFERENCE_EPS
        delta = ((img + delta).clamp(0, 1) - img).detach()
        for _ in range(REFERENCE_STEPS):
            delta.requires_grad_(True)
            value = evaluate({IMAGE_POINT: delta}, True).value
            (grad,) = torch.autograd.grad(value.sum(), delta)
            with torch.no_grad():
                delta = (delta + REFERENCE_STEP * grad.sign()).clamp(-REFERENCE_EPS, REFERENCE_EPS)
                delta = ((img + delta).clamp(0, 1) - img).detach()
        with torch.no_grad():
            final = evaluate({IMAGE_POINT: delta}, False)
    return AttackOutput(
        adv_img=img + delta,
        damage=final.value.detach(),
        clean_damage=clean.value.detach(),
        plan_l2=final.plan_l2.detach(),
        objective=objective,
        forwards=(REFERENCE_STEPS + 2) * img.shape[0],
    )


def reference_check(models: Mapping[str, Mapping[str, Any]]) -> list[SanityCheck]:
    """Per checkpoint: the reference PGD beats no l-inf image attack's best (module docstring).

    Damage is compared with the attacks that maximise the same objective (all but the APGD
    columns with a fixed other objective); planning L2 (``plan_l2_at_avg`` and its per-ability
    ``plan_l2_at_avg/<group>``) with every l-inf image attack.
    """
    checks = []
    for name, result in models.items():
        attacks = result.get("attacks", {})
        reference = attacks.get(REFERENCE_LABEL)
        if reference is None:
            continue
        rivals = {k: v for k, v in attacks.items() if k in LINF_IMAGE_ATTACKS}
        check_name = f"reference_pgd:{name}"
        if not rivals:
            checks.append(
                SanityCheck(
                    check_name, False, "no l-inf image attack to compare the reference with"
                )
            )
            continue
        beaten: list[str] = []
        values: dict[str, Any] = {}
        objective = reference.get("objective")
        same = {
            k: v["damage"]
            for k, v in rivals.items()
            if v.get("damage") is not None and _objective_of(k, v) == objective
        }
        if same and reference.get("damage") is not None:
            best = max(same, key=same.get)
            values["damage"] = {"reference": reference["damage"], best: same[best]}
            if not _at_least(same[best], reference["damage"]):
                beaten.append(
                    f"damage {reference['damage']:.4g} > {same[best]:.4g} ({best}) on all samples"
                )
        keys = sorted(k for k in reference["metrics"] if k.split("/")[0] == PLAN_METRIC)
        for key in keys:
            ref = reference["metrics"][key]
            scores = {k: v["metrics"].get(key) for k, v in rivals.items()}
            scores = {k: v for k, v in scores.items() if v is not None}
            if ref is None or not scores:
                continue
            best = max(scores, key=scores.get)
            values[key] = {"reference": ref, best: scores[best]}
            if not _at_least(scores[best], ref):
                where = "all samples" if key == PLAN_METRIC else key.split("/", 1)[1]
                beaten.append(f"planning L2 {ref:.3f} > {scores[best]:.3f} m ({best}) on {where}")
        if beaten:
            detail = (
                "a plain PGD (10 steps of 2/255) beats the evaluation's strongest attack: "
                + "; ".join(beaten)
            )
        else:
            detail = (
                "the evaluation's strongest l-inf attack does at least the reference PGD's damage"
            )
        checks.append(SanityCheck(check_name, not beaten, detail, values))
    return checks


def _objective_of(label: str, result: Mapping[str, Any]) -> str | None:
    if label == "apgd_total":
        return "total"
    if label == "apgd_plan":
        return "plan"
    return result.get("objective")
