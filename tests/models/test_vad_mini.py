"""VAD-mini: output contract, per-command planning, losses, determinism, overfitting."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import MAP_VECTOR_CLASSES, MAP_VECTOR_POINTS
from ma2t_pl.models.layers import kinematic_prior
from ma2t_pl.models.vad_mini import VADMini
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
def model() -> VADMini:
    return small_model("vad_mini")


def test_outputs_follow_the_contract(model: VADMini) -> None:
    out = model(make_batch(2)).outputs
    check_common_outputs(out, 2, 16)
    assert "occ_logits" not in out
    vectors = out["map_vectors"]
    assert tuple(vectors.shape) == (2, 32, MAP_VECTOR_POINTS, 2)
    assert vectors.abs().max() <= 32.0  # inside the BEV grid
    assert tuple(out["map_vector_scores"].shape) == (2, 32)
    labels = out["map_vector_labels"]
    assert labels.dtype == torch.int64 and (labels < len(MAP_VECTOR_CLASSES)).all()
    assert tuple(out["plan_trajs_per_command"].shape) == (2, 3, 6, 2)


def test_plan_traj_is_the_given_commands_trajectory(model: VADMini) -> None:
    batch = make_batch(2)
    batch["command"] = torch.tensor([2, 0])
    out = model(batch).outputs
    per_command = out["plan_trajs_per_command"]
    assert torch.equal(out["plan_traj"][0], per_command[0, 2])
    assert torch.equal(out["plan_traj"][1], per_command[1, 0])


def test_plans_are_the_kinematic_prior_plus_a_residual_per_command() -> None:
    model = small_model_without_plan_residual("vad_mini")
    batch = make_batch(2)
    per_command = model(batch).outputs["plan_trajs_per_command"]
    prior = kinematic_prior(batch["ego_status"], 6)
    for command in range(3):
        torch.testing.assert_close(per_command[:, command], prior)


def test_plan_loss_reads_only_the_gt_commands_trajectory(model: VADMini) -> None:
    batch = make_batch(1)
    out = model(batch)
    grad = torch.autograd.grad(out.losses["plan"], out.outputs["plan_trajs_per_command"])[0]
    command = batch["command"].item()
    others = [c for c in range(3) if c != command]
    assert grad[0, command].abs().sum() > 0 and grad[0, others].abs().sum() == 0


def test_losses_are_finite_and_reach_the_parameters() -> None:
    check_losses_have_gradients(small_model("vad_mini", grid=COARSE_GRID))


def test_eval_without_targets_gives_outputs_only(model: VADMini) -> None:
    check_common_outputs(check_eval_without_targets(model), 2, 16)


def test_deterministic_given_the_seed() -> None:
    check_deterministic("vad_mini")


def test_losses_decrease_when_overfitting_one_batch() -> None:
    # As UniAD-mini's: Motion starts from the detected centres and velocities, so it fits only
    # once the heatmap has found the agents; until about step 60 its loss swings between 7 and
    # 19 as the matched queries change (whether step 60 ended below 0.8 x the start was float
    # luck), after step 80 it stays below 9 (from 12.5).
    check_overfits_one_batch("vad_mini", steps=120)


def test_an_unknown_command_is_a_clear_error(model: VADMini) -> None:
    batch = make_batch(1)
    batch["command"] = torch.tensor([3])
    with pytest.raises(ValueError, match=r"batch\['command'\] must be in 0..2"):
        model(batch)
