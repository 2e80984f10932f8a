"""UniAD-mini: output contract, losses, eval without targets, determinism, overfitting."""

from __future__ import annotations

import math

import pytest
import torch

from datamodules.spec import OCC_FRAMES
from ma2t_pl.models.layers import kinematic_prior
from ma2t_pl.models.uniad_mini import UniADMini
from tests.fake_batch import make_batch
from tests.models.model_checks import (
    COARSE_GRID,
    check_common_outputs,
    check_deterministic,
    check_eval_without_targets,
    check_losses_have_gradients,
    check_overfits_one_batch,
    small_model,
    small_model_without_plan_residual,
)


@pytest.fixture(scope="module")
def model() -> UniADMini:
    return small_model("uniad_mini")


def test_outputs_follow_the_contract(model: UniADMini) -> None:
    out = model(make_batch(2)).outputs
    check_common_outputs(out, 2, 16)
    assert tuple(out["occ_logits"].shape) == (2, OCC_FRAMES, 64, 64)


def test_motion_trajectories_are_offsets_on_constant_velocity() -> None:
    model = small_model("uniad_mini")
    last = model.motion.head.traj[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(0.5)  # every step moves (0.5, 0.5): cumulative offsets 0.5 k
    out = model(make_batch(1)).outputs
    k = torch.arange(1.0, 13.0)[:, None]  # step k is k * 0.5 s ahead
    boxes = out["det_boxes"][:, :, None, None]
    expected = boxes[..., :2] + boxes[..., 7:9] * (k * 0.5) + k * 0.5
    torch.testing.assert_close(out["motion_trajs"], expected.expand_as(out["motion_trajs"]))


def test_losses_are_finite_and_reach_the_parameters() -> None:
    check_losses_have_gradients(small_model("uniad_mini", grid=COARSE_GRID))


def test_eval_without_targets_gives_outputs_only(model: UniADMini) -> None:
    out = check_eval_without_targets(model)
    check_common_outputs(out, 2, 16)


def test_partial_targets_are_an_error(model: UniADMini) -> None:
    batch = make_batch(1)
    del batch["occ_future"]
    with pytest.raises(KeyError, match="occ_future"):
        model(batch)


def test_deterministic_given_the_seed() -> None:
    check_deterministic("uniad_mini")


def test_command_changes_the_plan(model: UniADMini) -> None:
    batch = make_batch(1)
    plans = []
    for command in range(3):
        batch["command"] = torch.tensor([command])
        plans.append(model(batch).outputs["plan_traj"])
    assert not torch.equal(plans[0], plans[1]) and not torch.equal(plans[1], plans[2])


def test_losses_decrease_when_overfitting_one_batch() -> None:
    # The queries sit at heatmap peaks: Motion can only fit once the heatmap has found the agents
    # (about 80 steps on one batch), so this runs longer than VAD-mini's check.
    check_overfits_one_batch("uniad_mini", steps=120)


def test_kinematic_prior_goes_straight_ahead_and_turns_left_with_positive_yaw_rate() -> None:
    status = torch.tensor([[2.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, math.pi / 2]])
    prior = kinematic_prior(status, 2)
    torch.testing.assert_close(prior[0], torch.tensor([[0.0, 1.0], [0.0, 2.0]]))
    # 1 m per 0.5 s step along the midpoint heading: 90 deg + 22.5 deg, then + 67.5 deg
    first = torch.tensor([-math.sin(math.pi / 8), math.cos(math.pi / 8)])
    second = torch.tensor([-math.sin(3 * math.pi / 8), math.cos(3 * math.pi / 8)])
    torch.testing.assert_close(prior[1], torch.stack([first, first + second]))


def test_kinematic_prior_accelerates_and_a_braking_ego_stops_without_reversing() -> None:
    # 4 m/s, +2 m/s^2: x = 4 t + t^2 at t = 0.5, 1, 1.5, 2 s
    # 4 m/s, -4 m/s^2: stops after 1 s, 1.5 m then 0.5 m, then stays
    status = torch.tensor([[4.0, 2.0, 0.0, 0.0], [4.0, -4.0, 0.0, 0.0]])
    prior = kinematic_prior(status, 4)
    torch.testing.assert_close(prior[0, :, 1], torch.tensor([2.25, 5.0, 8.25, 12.0]))
    torch.testing.assert_close(prior[1, :, 1], torch.tensor([1.5, 2.0, 2.0, 2.0]))
    assert prior[..., 0].abs().max() < 1e-6  # straight ahead (cos of 90 degrees)


def test_plan_is_the_kinematic_prior_plus_the_residual() -> None:
    model = small_model_without_plan_residual("uniad_mini")
    batch = make_batch(2)
    out = model(batch).outputs
    torch.testing.assert_close(out["plan_traj"], kinematic_prior(batch["ego_status"], 6))
