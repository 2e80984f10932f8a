"""Adaptive attacks on the analytic model: configs per kind, budgets, per-sample damage."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import PointBudget
from ma2t_pl.evaluation import adaptive_attack, adaptive_config


def test_adaptive_configs_match_the_paper(analytic_model):
    budget = PointBudget("linf", 8 / 255)
    objectives = {"module_wise": "total", "sub_loss": "sub_loss", "plan_targeted": "plan"}
    for kind, objective in objectives.items():
        paper = adaptive_config(analytic_model, kind, budget, step_rule="paper")
        assert paper.objective == objective and paper.steps == 5
        assert paper.points["img"].eps == pytest.approx(8 / 255)
        assert paper.points["feat"].norm == "linf" and paper.points["feat"].eps == 0.2
        # the paper's protocol: steps of eps / K at every point
        assert paper.points["img"].step_size == pytest.approx(8 / 255 / 5)
        assert paper.points["feat"].step_size == pytest.approx(0.2 / 5)
        # the default: Madry et al.'s 2.5 eps / K, K = 10
        madry = adaptive_config(analytic_model, kind, budget)
        assert madry.steps == 10 and madry.objective == objective
        assert madry.points["img"].step_size == pytest.approx(2.5 * 8 / 255 / 10)
        assert madry.points["feat"].step_size == pytest.approx(2.5 * 0.2 / 10)
    with pytest.raises(ValueError, match="adaptive attack must be one of"):
        adaptive_config(analytic_model, "targeted", budget)


@pytest.mark.parametrize("kind", ["module_wise", "sub_loss", "plan_targeted"])
def test_adaptive_attack_keeps_budgets_and_raises_damage(analytic_model, analytic_batch, kind):
    out = adaptive_attack(analytic_model, analytic_batch, kind, restarts=2, seed=3)
    assert out.noise["feat"].abs().max() <= 0.2 + 1e-6
    assert out.noise["img"].abs().max() <= 8 / 255 + 1e-6
    adv = analytic_batch["img"] + out.noise["img"]
    assert adv.min() >= 0 and adv.max() <= 1
    assert (out.damage > out.clean_damage).all()
    again = adaptive_attack(analytic_model, analytic_batch, kind, restarts=2, seed=3)
    torch.testing.assert_close(again.noise["feat"], out.noise["feat"])
