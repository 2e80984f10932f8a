"""Every registered image attack on the analytic model: budget, pixel range, damage, seeds."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import PointBudget
from ma2t_pl.adversary.norms import per_sample_norm
from ma2t_pl.evaluation import ATTACKS, default_image_eps, get_attack
from ma2t_pl.evaluation.objectives import damage_evaluator
from ma2t_pl.evaluation.threat import IMAGE_POINT

NORM_OF = {"pgd_l2": "l2", "pgd_l1": "l1"}
P = {"linf": float("inf"), "l2": 2.0, "l1": 1.0}
FAST = {"square": {"steps": 40}, "autoattack": {"square_queries": 40}}


def test_default_budgets_scale_with_the_image_size():
    shape = (6, 3, 72, 128)
    assert default_image_eps("linf", shape) == pytest.approx(8 / 255)
    assert default_image_eps("l2", shape) == pytest.approx(0.5 * (165888 / 3072) ** 0.5)
    assert default_image_eps("l2", shape) == pytest.approx(3.674, abs=1e-3)
    assert default_image_eps("l1", shape) == pytest.approx(648.0)


@pytest.mark.parametrize("name", list(ATTACKS))
def test_attack_keeps_budget_and_range_and_raises_its_objective(
    name, analytic_model, analytic_batch
):
    norm = NORM_OF.get(name, "linf")
    eps = {"linf": 0.03, "l2": 0.5, "l1": 4.0}[norm]
    out = get_attack(name)(
        analytic_model, analytic_batch, PointBudget(norm, eps), seed=1, **FAST.get(name, {})
    )
    clean = analytic_batch["img"]
    assert out.adv_img.shape == clean.shape
    assert out.adv_img.min() >= 0 and out.adv_img.max() <= 1
    assert (per_sample_norm(out.adv_img - clean, P[norm]) <= eps * (1 + 1e-5)).all()
    assert (out.damage > out.clean_damage).all()
    # The reported damage is the objective at the returned images.
    evaluate = damage_evaluator(analytic_model, analytic_batch, out.objective)
    again = evaluate({IMAGE_POINT: out.adv_img - clean}, False)
    torch.testing.assert_close(again.value, out.damage)
    torch.testing.assert_close(again.plan_l2, out.plan_l2)


FIRST_RESTART_FROM_CLEAN = {"fgsm", "mifgsm", "pgd_linf", "pgd_l2", "pgd_l1"}


@pytest.mark.parametrize("name", ["pgd_linf", "square"])
def test_attack_is_deterministic_for_a_seed(name, analytic_model, analytic_batch):
    attack = get_attack(name)
    kwargs = {"steps": 10} if name == "square" else {"restarts": 2}
    a = attack(analytic_model, analytic_batch, seed=4, **kwargs)
    b = attack(analytic_model, analytic_batch, seed=4, **kwargs)
    torch.testing.assert_close(a.adv_img, b.adv_img)
    if name in FIRST_RESTART_FROM_CLEAN:
        # the first restart starts at the clean image: with one restart the seed plays no part
        one = attack(analytic_model, analytic_batch, seed=4, restarts=1)
        other = attack(analytic_model, analytic_batch, seed=5, restarts=1)
        assert torch.equal(one.adv_img, other.adv_img)
    else:
        c = attack(analytic_model, analytic_batch, seed=5, **kwargs)
        assert not torch.equal(a.adv_img, c.adv_img)


def test_plan_objective_is_the_planning_loss_per_sample(analytic_model, analytic_batch):
    out = get_attack("apgd_plan")(analytic_model, analytic_batch, steps=2, restarts=1)
    # The analytic planning loss with all steps valid is the planning L2 itself.
    torch.testing.assert_close(out.damage, out.plan_l2)
    with pytest.raises(ValueError, match="apgd_plan attacks the 'plan' objective"):
        get_attack("apgd_plan")(analytic_model, analytic_batch, objective="total")


def test_attack_with_the_wrong_norm_is_refused(analytic_model, analytic_batch):
    with pytest.raises(ValueError, match="l2 norm"):
        get_attack("pgd_l2")(analytic_model, analytic_batch, PointBudget("linf", 0.1))
    with pytest.raises(ValueError, match="APGD works in the linf or l2"):
        get_attack("apgd_total")(analytic_model, analytic_batch, PointBudget("l1", 1.0))
    with pytest.raises(KeyError, match="unknown attack 'cw'"):
        get_attack("cw")


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_ensemble_is_the_per_sample_worst_of_its_members_and_of_pgd(
    norm, analytic_model, analytic_batch
):
    from ma2t_pl.evaluation.apgd import apgd
    from ma2t_pl.evaluation.square import square
    from ma2t_pl.evaluation.white_box import pgd

    budget = PointBudget(norm, {"linf": 0.03, "l2": 0.5}[norm])
    common = {"seed": 2, "weights": None}
    out = get_attack("autoattack")(
        analytic_model, analytic_batch, budget, steps=3, restarts=2, apgd_steps=4,
        apgd_restarts=1, square_queries=30, **common,
    )  # fmt: skip
    members = [
        apgd(analytic_model, analytic_batch, budget, steps=4, restarts=1, objective=o, **common)
        for o in ("total", "plan")
    ]
    members.append(
        pgd(
            analytic_model, analytic_batch, budget, steps=3, restarts=2, objective="total", **common
        )
    )
    if norm == "linf":
        members.append(square(analytic_model, analytic_batch, budget, steps=30, **common))
    evaluate = damage_evaluator(analytic_model, analytic_batch, "total")
    clean = analytic_batch["img"]
    scores = torch.stack([evaluate({IMAGE_POINT: m.adv_img - clean}, False).value for m in members])
    torch.testing.assert_close(out.damage, scores.max(0).values)  # per sample, not per batch
    assert (out.damage >= members[2].damage).all()  # never below PGD's, sample by sample
