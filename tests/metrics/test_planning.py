import math

import pytest
import torch

from ma2t_pl.metrics.planning import PlanningMetric, box_corners, boxes_overlap, ego_headings
from tests.metrics.builders import make_batch, make_outputs


def _square(cx: float, cy: float, yaw: float, side: float = 2.0) -> torch.Tensor:
    t = torch.tensor
    return box_corners(t([cx, cy]), t(yaw), t(side), t(side))


def test_rotated_square_clear_of_the_corner_is_separated_although_bounding_boxes_overlap():
    # A = [-1, 1]^2. B, a 2 m square turned 45 deg at (2.3, 2.3), has its near edge on
    # x + y = 4.6 - sqrt(2) = 3.19 > 2 (A's corner (1, 1)): apart, yet its axis-aligned
    # bounding box [0.89, 3.71]^2 overlaps A.
    a = _square(0.0, 0.0, 0.0)
    assert not bool(boxes_overlap(a, _square(2.3, 2.3, math.pi / 4)))
    # At (1.6, 1.6) the edge is x + y = 1.79 < 2: A's corner pokes into B.
    assert bool(boxes_overlap(a, _square(1.6, 1.6, math.pi / 4)))


def test_touching_counts_as_overlap_and_a_gap_does_not():
    a = _square(0.0, 0.0, 0.0)
    assert bool(boxes_overlap(a, _square(2.0, 0.0, 0.0)))  # shared edge x = 1
    assert not bool(boxes_overlap(a, _square(2.001, 0.0, 0.0)))
    # A 45 deg square at (c, c) has its near edge on x + y = 2c - sqrt(2); it touches A's
    # corner (1, 1) at c = 1 + sqrt(2) / 2.
    c = 1.0 + math.sqrt(2.0) / 2
    assert bool(boxes_overlap(a, _square(c - 1e-5, c - 1e-5, math.pi / 4)))
    assert not bool(boxes_overlap(a, _square(c + 1e-3, c + 1e-3, math.pi / 4)))


def test_heading_follows_travel_and_starts_forward():
    plan = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]]])
    # no move yet -> +y; then +x; then +y; standing still keeps the last heading
    expected = torch.tensor([[math.pi / 2, 0.0, math.pi / 2, math.pi / 2]])
    torch.testing.assert_close(ego_headings(plan), expected)


def test_l2_both_conventions_with_a_masked_step():
    gt = torch.zeros(2, 6, 2)
    plan = torch.zeros(2, 6, 2)
    plan[0, :, 0] = torch.arange(1.0, 7.0)  # sample 0 misses by k + 1 m at step k; sample 1 by 0
    mask = torch.ones(2, 6)
    mask[1, 5] = 0.0  # sample 1 has no 3 s target
    metric = PlanningMetric(convention="both")
    metric.update(
        make_outputs(2, plan_traj=plan), make_batch(2, ego_fut_traj=gt, ego_fut_mask=mask)
    )
    out = {k: float(v) for k, v in metric.compute().items()}
    # per-step means: [1, 2, 3, 4, 5] / 2 and 6 / 1 = [0.5, 1, 1.5, 2, 2.5, 6]
    assert out["plan_l2_at_1s"] == pytest.approx(1.0)
    assert out["plan_l2_at_2s"] == pytest.approx(2.0)
    assert out["plan_l2_at_3s"] == pytest.approx(6.0)
    assert out["plan_l2_at_avg"] == pytest.approx(3.0)
    assert out["plan_l2_upto_1s"] == pytest.approx(0.75)  # (0.5 + 1) / 2
    assert out["plan_l2_upto_2s"] == pytest.approx(1.25)  # (0.5 + 1 + 1.5 + 2) / 4
    assert out["plan_l2_upto_3s"] == pytest.approx(2.25)  # 13.5 / 6
    assert out["plan_l2_upto_avg"] == pytest.approx(4.25 / 3)


def test_default_is_uniad_at_step_keys_only():
    metric = PlanningMetric()
    metric.update(make_outputs(1), make_batch(1))
    keys = set(metric.compute())
    assert "plan_l2_at_3s" in keys and "plan_col_at_3s" in keys
    assert not any("upto" in k for k in keys)


def test_collision_uses_travel_heading_and_the_agent_step():
    # ego drives along +x at 2.5 m per step, so its 4.084 m length lies along x
    plan = torch.zeros(2, 6, 2)
    plan[:, :, 0] = 2.5 * torch.arange(1.0, 7.0)
    batch = make_batch(2, 1)
    x3 = float(plan[0, 3, 0])
    # a car (length along x) 2.6 m ahead at step 3: x in [x3 + 0.6, x3 + 4.6] overlaps the ego's
    # [x3 - 2.04, x3 + 2.04]; an ego wrongly heading +y (x in +-0.93) would miss it
    batch["agent_fut_traj"][0, 0, :, 0] = x3 + 2.6
    batch["agent_fut_mask"][0, 0] = 0.0
    batch["agent_fut_mask"][0, 0, 3] = 1.0  # annotated only at step 3 (it overlaps at 4 and 5 too)
    # sample 1's slot is padding, although its box at the origin overlaps the ego at step 0
    batch["agent_mask"][1, 0] = False
    metric = PlanningMetric(convention="both")
    metric.update(make_outputs(2, plan_traj=plan), batch)
    out = {k: float(v) for k, v in metric.compute().items()}
    # per-step collision rate: 0.5 at step 3 (1 of 2 samples), 0 elsewhere
    assert out["plan_col_at_1s"] == 0.0
    assert out["plan_col_at_2s"] == pytest.approx(0.5)
    assert out["plan_col_at_3s"] == 0.0
    assert out["plan_col_at_avg"] == pytest.approx(0.5 / 3)
    assert out["plan_col_upto_2s"] == pytest.approx(0.125)  # 0.5 / 4
    assert out["plan_col_upto_3s"] == pytest.approx(0.5 / 6)


def test_bad_convention_and_bad_shape_are_named():
    with pytest.raises(ValueError, match="convention"):
        PlanningMetric(convention="vad")
    with pytest.raises(ValueError, match="plan_traj"):
        PlanningMetric().update(make_outputs(1, plan_traj=torch.zeros(1, 5, 2)), make_batch(1))
