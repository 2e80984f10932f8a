"""Planning L2 and collision rate per Bench2Drive ability, against hand-computed values."""

import pytest
import torch

from datamodules import spec
from ma2t_pl.metrics.abilities import GROUPS, AbilityPlanningMetric, ability_groups
from tests.metrics.builders import make_batch, make_outputs

SIGNS = spec.ABILITIES.index("traffic_signs")
BRAKE = spec.ABILITIES.index("emergency_brake")


def scenario_batch() -> tuple[dict, dict]:
    """Four samples 20 m right of the origin, each planned a fixed distance off its target."""

    b = 4
    gt = torch.zeros(b, 6, 2)
    gt[..., 0] = 20.0
    gt[..., 1] = torch.arange(1.0, 7.0)
    plan = gt.clone()
    plan[:, :, 0] += torch.tensor([1.0, 3.0, 0.5, 2.0])[:, None]  # off by 1, 3, 0.5, 2 m
    mask = torch.ones(b, 6)
    mask[3, 0] = 0.0  # the emergency-brake sample has no 0.5 s target (the "at" values skip it)
    batch = make_batch(b, 1, ego_fut_traj=gt, ego_fut_mask=mask)
    batch["ability"] = torch.tensor([SIGNS, SIGNS, spec.ABILITY_NONE, BRAKE])
    # one car, real only in sample 1, on sample 1's 2 s waypoint (step 3) and far away otherwise
    batch["agent_mask"][:] = torch.tensor([[False], [True], [False], [False]])
    batch["agent_fut_traj"][:] = -30.0
    batch["agent_fut_traj"][1, 0, 3] = plan[1, 3]
    return make_outputs(b, plan_traj=plan), batch


def test_per_ability_values_and_only_abilities_with_samples():
    metric = AbilityPlanningMetric()
    metric.update(*scenario_batch())
    out = {k: float(v) for k, v in metric.compute().items()}
    assert out == pytest.approx(
        {
            "plan_l2_at_avg/traffic_signs": 2.0,  # (1 + 3) / 2 at every step
            "plan_col_at_avg/traffic_signs": 1 / 6,  # 1 s: 0, 2 s: 1/2, 3 s: 0
            "plan_l2_at_avg/free": 0.5,
            "plan_col_at_avg/free": 0.0,
            "plan_l2_at_avg/emergency_brake": 2.0,
            "plan_col_at_avg/emergency_brake": 0.0,
        }
    )
    # merging, overtaking and give_way have no samples: no key at all, neither 0 nor NaN


def test_a_group_whose_samples_lack_a_horizon_reports_nothing():
    out, batch = scenario_batch()
    batch["ego_fut_mask"][3, 3] = 0.0  # now emergency_brake has no 2 s target: its avg is undefined
    metric = AbilityPlanningMetric()
    metric.update(out, batch)
    keys = set(metric.compute())
    assert "plan_l2_at_avg/emergency_brake" not in keys and "plan_l2_at_avg/free" in keys


def test_upto_convention_and_batches_without_abilities():
    out, batch = scenario_batch()
    metric = AbilityPlanningMetric(convention="both")
    metric.update(out, batch)
    without = {k: v for k, v in batch.items() if k != "ability"}  # real nuScenes: no ability
    metric.update(out, without)
    res = {k: float(v) for k, v in metric.compute().items()}
    # upto for traffic signs: collisions (0, 0, 0, 1/2, 0, 0) -> up to 1 s 0, 2 s 1/8, 3 s 1/12
    assert res["plan_col_upto_avg/traffic_signs"] == pytest.approx((1 / 8 + 1 / 12) / 3)
    assert res["plan_l2_at_avg/traffic_signs"] == pytest.approx(
        2.0
    )  # the skipped batch adds nothing
    plain = AbilityPlanningMetric()
    plain.update(out, without)
    assert plain.compute() == {}


def test_groups_name_every_ability_then_free():
    assert GROUPS[-1] == "free" and GROUPS[:-1] == spec.ABILITIES
    assert ability_groups(torch.tensor([-1, 0, 4])).tolist() == [5, 0, 4]
    with pytest.raises(ValueError, match=r"ability'\] holds \[-2, 5\]"):
        ability_groups(torch.tensor([-2, 5, 1]))
