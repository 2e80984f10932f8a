"""Budgets and attack settings: validation names the option, defaults follow the paper."""

from __future__ import annotations

import math

import pytest

from ma2t_pl.adversary import (
    REFERENCE_IMAGE_EPS,
    AdversaryConfig,
    PointBudget,
    image_budget_from_paper,
    make_norm,
)
from ma2t_pl.adversary.norms import L1, L2, Linf


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"norm": "l3", "eps": 0.1}, "PointBudget.norm"),
        ({"norm": "linf", "eps": 0.0}, "PointBudget.eps"),
        ({"norm": "linf", "eps": -1.0}, "PointBudget.eps"),
        ({"norm": "linf", "eps": math.nan}, "PointBudget.eps"),
        ({"norm": "linf", "eps": 0.1, "step_size": 0.0}, "PointBudget.step_size"),
        ({"norm": "l1", "eps": 1.0, "l1_sparsity": 1.5}, "PointBudget.l1_sparsity"),
    ],
)
def test_bad_budget_names_the_option(kwargs, option):
    with pytest.raises(ValueError, match=option):
        PointBudget(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"steps": 0}, "AdversaryConfig.steps"),
        ({"steps": 2.5}, "AdversaryConfig.steps"),
        ({"momentum": -0.1}, "AdversaryConfig.momentum"),
        ({"objective": "max"}, "AdversaryConfig.objective"),
        ({"bn_mode": "frozen"}, "AdversaryConfig.bn_mode"),
    ],
)
def test_bad_attack_setting_names_the_option(kwargs, option):
    with pytest.raises(ValueError, match=option):
        AdversaryConfig(points={"img": PointBudget("linf", 0.1)}, **kwargs)


def test_empty_points_are_refused():
    with pytest.raises(ValueError, match="AdversaryConfig.points"):
        AdversaryConfig(points={})


def test_unknown_injection_point_is_named_with_the_known_ones(model):
    config = AdversaryConfig(points={"lidar": PointBudget("linf", 0.1)})
    with pytest.raises(ValueError, match=r"points\['lidar'\].*known: img, track_motion"):
        config.validate_for(model)


def test_plan_objective_needs_a_plan_loss(model):
    config = AdversaryConfig(
        points={"img": PointBudget("linf", 0.1)}, objective="plan", plan_loss="planning"
    )
    with pytest.raises(ValueError, match="AdversaryConfig.plan_loss 'planning'"):
        config.validate_for(model)


def test_budgets_from_mappings_and_the_papers_step_rule():
    config = AdversaryConfig(points={"img": {"norm": "l1", "eps": 2.0}}, steps=4)
    assert config.points["img"] == PointBudget("l1", 2.0)
    assert config.norms()["img"] == L1(2.0, 0.5)  # training: eps / steps
    explicit = AdversaryConfig(points={"a": PointBudget("linf", 0.1, step_size=0.05)})
    assert explicit.norms()["a"] == Linf(0.1, 0.05)
    budget = PointBudget("l2", 1.0)
    assert budget.make_norm(budget.step(10, "madry")) == L2(1.0, 0.25)  # 2.5 eps / K


def test_one_norm_factory_names_the_norm():
    assert make_norm("l1", 2.0, 0.5, l1_sparsity=0.1) == L1(2.0, 0.5, sparsity=0.1)
    with pytest.raises(ValueError, match="norm must be one of linf, l2, l1, got 'l3'"):
        make_norm("l3", 1.0, 0.1)


def test_paper_budget_conversion():
    assert image_budget_from_paper(0.8) == pytest.approx(0.8 / 255)
    assert image_budget_from_paper(8) == pytest.approx(REFERENCE_IMAGE_EPS)
