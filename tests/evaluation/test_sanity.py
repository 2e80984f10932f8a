"""Sanity checks pass on a working attack and flag a broken attack or a gradient-free model."""

from __future__ import annotations

import torch

from ma2t_pl.adversary import PointBudget
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.sanity import (
    UNBOUNDED_FACTOR,
    batch_checks,
    budget_check,
    comparison_checks,
    input_gradient_check,
    transfer_checks,
    unbounded_check,
)
from ma2t_pl.evaluation.threat import AttackOutput, default_image_budget


def no_noise_attack(model, batch, budget=None, **kwargs) -> AttackOutput:
    """A broken attack: returns the clean images whatever the budget."""
    honest = ATTACKS["fgsm"](model, batch)
    clean = honest.clean_damage
    return AttackOutput(batch["img"].clone(), clean, clean, honest.plan_l2 * 0, "total", 0)


def by_name(checks):
    return {c.name: c for c in checks}


def test_batch_checks_pass_on_a_working_attack(analytic_model, analytic_batch):
    checks = by_name(batch_checks(analytic_model, analytic_batch, steps=3, restarts=1))
    assert set(checks) == {
        "input_gradient", "budget", "steps", "pgd_vs_fgsm", "pgd_vs_random", "unbounded",
    }  # fmt: skip
    fine = {k: c for k, c in checks.items() if k != "pgd_vs_fgsm"}
    assert all(c.passed for c in fine.values()), [c.detail for c in fine.values()]
    budget = checks["budget"].values
    assert budget["damage"][-1] > budget["clean_damage"]
    unbounded = checks["unbounded"].values
    assert unbounded["attacked"] >= UNBOUNDED_FACTOR * unbounded["clean"]


def test_pgd_weaker_than_fgsm_is_flagged(analytic_model, analytic_batch):
    """A broken PGD that uses a quarter of the budget cannot match FGSM's full step on the nearly
    linear analytic objective; the check must say so."""
    eps = default_image_budget("linf", analytic_batch["img"]).eps

    def weak_pgd(model, batch, **kwargs):
        return ATTACKS["pgd_linf"](model, batch, PointBudget("linf", eps / 4), **kwargs)

    (vs_fgsm, vs_random) = comparison_checks(analytic_model, analytic_batch, pgd=weak_pgd, steps=3)
    assert vs_fgsm.values["pgd"] < vs_fgsm.values["other"]
    assert not vs_fgsm.passed and "less than that of FGSM" in vs_fgsm.detail
    assert vs_random.passed


def test_an_attack_that_returns_no_noise_is_flagged(analytic_model, analytic_batch):
    budget = budget_check(analytic_model, analytic_batch, no_noise_attack)
    assert not budget.passed and "does no damage" in budget.detail
    unbounded = unbounded_check(analytic_model, analytic_batch, no_noise_attack)
    assert not unbounded.passed


def test_a_model_without_input_gradient_is_flagged(analytic_model, analytic_batch):
    analytic_model.a.zero_()
    analytic_model.v.zero_()  # outputs no longer depend on the images
    check = input_gradient_check(analytic_model, analytic_batch)
    assert not check.passed
    assert check.values["grad_l2_per_sample"] == [0.0, 0.0, 0.0]


def _entry(kind: str, value: float) -> dict:
    return {"kind": kind, "metrics": {"plan_l2_at_avg": value}}


def test_transfer_stronger_than_white_box_is_flagged():
    def models(black: float) -> dict:
        transfer = {"attacks": {"fgsm": _entry("transfer", black)}, "strongest": "fgsm"}
        attacks = {"clean": _entry("clean", 9.0), "pgd_linf": _entry("image", 2.0)}
        return {"ma2t": {"attacks": attacks, "transfer": {"vanilla": transfer}}}

    (weaker,) = transfer_checks(models(1.5))
    assert weaker.passed and weaker.name == "transfer:vanilla->ma2t"
    (stronger,) = transfer_checks(models(2.5))  # clean 9.0 is no white-box attack
    assert not stronger.passed and "more than" in stronger.detail


def test_reference_pgd_is_a_plain_bounded_loop(analytic_model, analytic_batch):
    from ma2t_pl.evaluation.objectives import damage_evaluator
    from ma2t_pl.evaluation.sanity import REFERENCE_EPS, reference_pgd
    from ma2t_pl.evaluation.threat import IMAGE_POINT

    out = reference_pgd(analytic_model, analytic_batch, objective="plan", seed=4)
    delta = out.adv_img - analytic_batch["img"]
    assert delta.abs().max() <= REFERENCE_EPS + 1e-6
    assert out.adv_img.min() >= 0 and out.adv_img.max() <= 1
    again = damage_evaluator(analytic_model, analytic_batch, "plan")({IMAGE_POINT: delta}, False)
    torch.testing.assert_close(again.value, out.damage)  # the last iterate's own damage
    assert out.damage.mean() > out.clean_damage.mean()
    same = reference_pgd(analytic_model, analytic_batch, objective="plan", seed=4)
    assert torch.equal(same.adv_img, out.adv_img)


def _attacked(damage, plan, objective="total", **groups):
    metrics = {"plan_l2_at_avg": plan, **{f"plan_l2_at_avg/{g}": v for g, v in groups.items()}}
    return {"kind": "image", "objective": objective, "damage": damage, "metrics": metrics}


def test_reference_check_fails_where_the_plain_pgd_beats_every_attack():
    from ma2t_pl.evaluation.sanity import reference_check

    strong = {
        "clean": {"kind": "clean", "objective": None, "damage": None, "metrics": {}},
        "fgsm": _attacked(2.0, 1.5, free=1.0),
        "autoattack": _attacked(3.0, 2.0, free=1.8),
        "apgd_plan": _attacked(9.0, 1.0, objective="plan"),  # other objective: not a damage rival
        "reference_pgd": _attacked(2.5, 1.9, free=1.7),
    }
    (passed,) = reference_check({"m": {"attacks": strong}})
    assert passed.passed and passed.name == "reference_pgd:m"

    weak = {k: v for k, v in strong.items() if k != "autoattack"}
    (failed,) = reference_check({"m": {"attacks": weak}})
    assert not failed.passed
    assert "damage 2.5 > 2 (fgsm) on all samples" in failed.detail
    assert "planning L2 1.900 > 1.500 m (fgsm) on all samples" in failed.detail
    assert "planning L2 1.700 > 1.000 m (fgsm) on free" in failed.detail

    one_group = dict(strong, reference_pgd=_attacked(2.5, 1.9, free=1.9))  # beaten on 'free' only
    (group,) = reference_check({"m": {"attacks": one_group}})
    assert not group.passed and "on free" in group.detail and "all samples" not in group.detail
