"""APGD does at least PGD's damage at the same budget and iteration count, on small real models.

Both attacks get l-inf 8/255, AutoAttack's 100 iterations and one restart, the same seed; PGD
runs both step rules (Madry et al.'s 2.5 eps / K, the paper's eps / K) and starts at the clean
image. The CI case is one untrained UniAD-mini sample under both objectives; the slow one adds
VAD-mini and a second batch (8 cases; APGD won all of them, by 1.8 % on average, when this was
written). At 5-50 iterations APGD's schedule is not made for the horizon and PGD with Madry's
steps often does more (``ma2t_pl.evaluation.apgd``).
"""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import PointBudget
from ma2t_pl.evaluation.apgd import APGD_STEPS, apgd
from ma2t_pl.evaluation.white_box import pgd
from ma2t_pl.models.uniad_mini import UniADMini
from ma2t_pl.models.vad_mini import VADMini
from tests.fake_batch import make_batch

BUDGET = PointBudget("linf", 8 / 255)


def tiny(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    if name == "uniad":
        return UniADMini(dim=16, bev_size=(8, 8), num_queries=8, num_map_queries=4).eval()
    return VADMini(dim=16, bev_size=(8, 8)).eval()


def compare(model: torch.nn.Module, batch: dict, objective: str) -> dict[str, float]:
    common = {"steps": APGD_STEPS, "restarts": 1, "objective": objective, "seed": 3}
    damage = {"apgd": apgd(model, batch, BUDGET, **common).damage.mean().item()}
    for rule in ("madry", "paper"):
        out = pgd(model, batch, BUDGET, step_rule=rule, **common)
        damage[rule] = out.damage.mean().item()
    return damage


@pytest.mark.parametrize("objective", ["total", pytest.param("plan", marks=pytest.mark.slow)])
def test_apgd_does_at_least_pgds_damage_on_uniad_mini(objective):
    damage = compare(
        tiny("uniad"), make_batch(batch_size=1, image_size=(32, 18), seed=1), objective
    )
    assert damage["apgd"] >= damage["madry"] and damage["apgd"] >= damage["paper"], damage


@pytest.mark.slow
@pytest.mark.parametrize("name", ["uniad", "vad"])
@pytest.mark.parametrize("batch_seed", [1, 2])
@pytest.mark.parametrize("objective", ["total", "plan"])
def test_apgd_does_at_least_pgds_damage_on_both_models(name, batch_seed, objective):
    batch = make_batch(batch_size=2, image_size=(32, 18), seed=batch_seed)
    damage = compare(tiny(name), batch, objective)
    assert damage["apgd"] >= damage["madry"] and damage["apgd"] >= damage["paper"], damage
