"""Smoke test on the real UniADMini: PGD and the plan-targeted adaptive attack do damage."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.evaluation import ADAPTIVE_FEATURE_EPS, adaptive_attack, get_attack
from ma2t_pl.models.uniad_mini import UniADMini
from tests.fake_batch import make_batch


@pytest.fixture(scope="module")
def uniad():
    torch.manual_seed(0)
    model = UniADMini(dim=16, bev_size=(8, 8), num_queries=8, num_map_queries=4)
    batch = make_batch(batch_size=2, image_size=(32, 18), seed=1)
    return model, batch


def test_pgd_raises_uniad_damage(uniad):
    model, batch = uniad
    out = get_attack("pgd_linf")(model, batch, steps=5, restarts=1)
    # the clean image is a candidate, so no sample gets less damage; the batch gets more
    # (on this untrained model a sample's heatmap peaks can reshuffle, so not every sample rises)
    assert (out.damage >= out.clean_damage).all()
    assert out.damage.mean() > out.clean_damage.mean()
    assert ((out.adv_img - batch["img"]).abs().amax() <= 8 / 255 + 1e-6).item()


def test_adaptive_plan_targeted_attack_raises_uniad_planning_loss(uniad):
    model, batch = uniad
    out = adaptive_attack(model, batch, "plan_targeted", steps=1)
    assert set(out.noise) == {p.name for p in model.injection_points}
    assert (out.damage > out.clean_damage).all()
    for name, delta in out.noise.items():
        bound = 8 / 255 if name == "img" else ADAPTIVE_FEATURE_EPS
        assert delta.abs().amax() <= bound + 1e-6
