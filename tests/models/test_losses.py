"""Loss terms against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from ma2t_pl.models.losses import (
    collision_loss,
    dice_bce_loss,
    has_targets,
    masked_l2_loss,
    polyline_l1_loss,
    set_classification_loss,
    wta_trajectory_loss,
)


def test_wta_picks_the_best_mode_and_scores_toward_it() -> None:
    gt = torch.stack([torch.arange(1.0, 4.0), torch.zeros(3)], -1)[None]  # [1, 3, 2]
    trajs = torch.stack([gt[0] + 3.0, gt[0] + 0.5, gt[0] - 1.0])[None]  # modes off by 3, .5, 1
    scores = torch.tensor([[0.0, 0.0, 1.0]], requires_grad=True)
    loss, best = wta_trajectory_loss(trajs, scores, gt, torch.ones(1, 3))
    assert best.tolist() == [1]
    # ADE of mode 1 is 0.5 * sqrt(2); CE toward mode 1 with logits (0, 0, 1)
    ce = -math.log(1 / (2 + math.e))
    assert loss.item() == pytest.approx(0.5 * math.sqrt(2) + 0.5 * ce, rel=1e-5)
    loss.backward()
    assert scores.grad[0, 1] < 0  # raising the best mode's score lowers the loss


def test_wta_ignores_rows_without_valid_steps() -> None:
    gt = torch.zeros(2, 4, 2)
    trajs = torch.ones(2, 2, 4, 2)
    trajs[1] = 100.0  # the second agent's predictions are wild but it has no annotated future
    mask = torch.tensor([[1.0, 1, 0, 0], [0, 0, 0, 0]])
    loss, _ = wta_trajectory_loss(trajs, torch.zeros(2, 2), gt, mask)
    assert loss.item() == pytest.approx(math.sqrt(2) + 0.5 * math.log(2), rel=1e-5)


def test_wta_without_rows_is_a_differentiable_zero() -> None:
    trajs = torch.zeros(0, 6, 12, 2, requires_grad=True)
    loss, _ = wta_trajectory_loss(
        trajs, torch.zeros(0, 6), torch.zeros(0, 12, 2), torch.zeros(0, 12)
    )
    assert loss.item() == 0.0 and loss.requires_grad


def _single_box(x: float, y: float, yaw: float) -> tuple[torch.Tensor, ...]:
    centres = torch.tensor([[[[x, y]]]])  # [B=1, A=1, T=1, 2]
    return centres, torch.tensor([[[yaw]]]), torch.tensor([[[2.0, 4.0]]]), torch.ones(1, 1, 1)


def test_collision_is_zero_far_from_agents() -> None:
    centres, yaws, sizes, valid = _single_box(20.0, 20.0, 0.3)
    assert collision_loss(torch.zeros(1, 1, 2), centres, yaws, sizes, valid).item() == 0.0


def test_collision_inside_a_box_matches_hand_value() -> None:
    # a point at the centre of a 2 m wide, 4 m long box: depth min(2 + m, 1 + m) = 1 + m
    centres, yaws, sizes, valid = _single_box(3.0, -2.0, 0.7)
    loss = collision_loss(torch.tensor([[[3.0, -2.0]]]), centres, yaws, sizes, valid)
    assert loss.item() == pytest.approx(2.5 * 1.0 + 1.0 * 1.5 + 0.25 * 2.0, rel=1e-6)


def test_collision_uses_the_box_heading() -> None:
    # 1.5 m along +y from the centre: inside a box whose length axis is +y, outside one along +x
    centres, _, sizes, valid = _single_box(0.0, 0.0, 0.0)
    point = torch.tensor([[[0.0, 1.5]]])
    along_y = collision_loss(
        point, centres, torch.tensor([[[math.pi / 2]]]), sizes, valid, (0.0,), (1.0,)
    )
    along_x = collision_loss(point, centres, torch.tensor([[[0.0]]]), sizes, valid, (0.0,), (1.0,))
    assert along_y.item() == pytest.approx(0.5, abs=1e-5)  # min(2 - 1.5, 1 - 0)
    assert along_x.item() == 0.0
    masked = collision_loss(
        point, centres, torch.tensor([[[math.pi / 2]]]), sizes, valid * 0, (0.0,), (1.0,)
    )
    assert masked.item() == 0.0


def test_dice_bce_at_zero_logits() -> None:
    target = torch.zeros(1, 1, 2, 2)
    target[0, 0, 0, 0] = 1.0
    loss = dice_bce_loss(torch.zeros(1, 1, 2, 2), target)
    dice = 1 - (2 * 0.5 + 1) / (4 * 0.5 + 1 + 1)
    assert loss.item() == pytest.approx(math.log(2) + dice, rel=1e-6)
    perfect = dice_bce_loss((target * 2 - 1) * 20, target)
    assert perfect.item() < 1e-3


def test_dice_bce_rejects_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="dense target shape"):
        dice_bce_loss(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 8, 8))


def test_masked_l2_counts_only_valid_steps() -> None:
    pred = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [9.0, 9.0]]])
    loss = masked_l2_loss(pred, torch.zeros(1, 3, 2), torch.tensor([[1.0, 1.0, 0.0]]))
    assert loss.item() == pytest.approx(2.5)


def test_set_classification_sends_unmatched_queries_to_no_object() -> None:
    logits = torch.zeros(1, 3, 3)  # two classes + no-object
    matches = [(torch.tensor([1]), torch.tensor([0]))]
    loss = set_classification_loss(logits, matches, torch.tensor([[1]]), no_object_weight=0.1)
    # every row's CE is log 3; the weighted mean over rows is still log 3
    assert loss.item() == pytest.approx(math.log(3), rel=1e-6)
    logits[0, 1, 1] = 10.0
    logits[0, [0, 2], 2] = 10.0
    assert set_classification_loss(logits, matches, torch.tensor([[1]])).item() < 1e-3
    assert F.cross_entropy(torch.zeros(1, 3), torch.tensor([0])).item() == pytest.approx(
        math.log(3)
    )


def test_polyline_l1_takes_the_closer_direction() -> None:
    line = torch.stack([torch.linspace(0, 1, 4), torch.zeros(4)], -1)[None]
    assert polyline_l1_loss(line, line.flip(1)).item() == pytest.approx(0.0, abs=1e-7)
    assert polyline_l1_loss(line, line + 0.25).item() == pytest.approx(0.5, rel=1e-6)


def test_has_targets_all_none_or_partial() -> None:
    keys = ("a", "b")
    assert has_targets({"a": 1, "b": 2}, keys, "M") is True
    assert has_targets({"c": 1}, keys, "M") is False
    with pytest.raises(KeyError, match="M: the batch has some targets but lacks b"):
        has_targets({"a": 1}, keys, "M")


def test_the_lead_loss_is_bce_on_a_lead_in_reach_plus_l1_on_its_gap_and_speed() -> None:
    from ma2t_pl.models.traffic_rules import LEAD_SPEED_SCALE, lead_loss

    reach = 48.0
    # labelled with a lead 12 m ahead at 5 m/s; labelled free road; a lead beyond reach
    # (out of the BEV: an absent one to the head); unlabelled (real nuScenes): no term at all
    lead = torch.tensor(
        [[1.0, 1.0, 12.0, 5.0], [1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 60.0, 9.0], [0.0, 0.0, 0.0, 0.0]]
    )
    out = {
        "lead_logit": torch.tensor([2.0, -1.0, 0.5, 7.0]),
        "lead_gap": torch.tensor([24.0, 14.4, 43.2, 4.8]),  # m
        "lead_speed": torch.tensor([2.0, 0.0, 0.0, 30.0]),  # m/s
    }
    bce = [math.log1p(math.exp(-2.0)), math.log1p(math.exp(-1.0)), math.log1p(math.exp(0.5))]
    l1 = abs(24.0 - 12.0) / reach + abs(2.0 - 5.0) / LEAD_SPEED_SCALE
    assert lead_loss(out, lead, reach).item() == pytest.approx(sum(bce) / 3 + l1, rel=1e-5)
    unlabelled = lead_loss(out, torch.zeros(4, 4), reach)
    assert unlabelled.item() == 0.0
