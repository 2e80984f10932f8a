"""The trivial baselines against hand-computed values."""

from __future__ import annotations

import math

import torch

from ma2t_pl.baselines import (
    command_mean_planner,
    constant_velocity_motion,
    plan_l2_at_steps,
)
from ma2t_pl.cli import main


def test_plan_l2_takes_the_value_at_1_2_3_seconds_and_skips_masked_samples():
    target = torch.zeros(2, 6, 2)
    pred = torch.zeros(2, 6, 2)
    pred[0, :, 0] = torch.arange(1.0, 7.0)  # errors 1..6 -> at steps 1, 3, 5: 2, 4, 6
    pred[1, :, 1] = 10.0  # error 10 everywhere, but masked at 3 s
    mask = torch.ones(2, 6)
    mask[1, 5] = 0
    out = plan_l2_at_steps(pred, target, mask)
    assert out["plan_l2_1s"] == (2 + 10) / 2
    assert out["plan_l2_2s"] == (4 + 10) / 2
    assert out["plan_l2_3s"] == 6.0
    assert math.isclose(out["plan_l2_avg"], (6 + 7 + 6) / 3)


def test_command_mean_uses_fully_observed_samples_of_each_command():
    traj = torch.stack([torch.full((6, 2), 1.0), torch.full((6, 2), 3.0), torch.full((6, 2), 9.0)])
    mask = torch.ones(3, 6)
    mask[2, 4] = 0  # partly observed: left out
    train = {"ego_fut_traj": traj, "ego_fut_mask": mask, "command": torch.tensor([2, 2, 2])}
    means = command_mean_planner(train)
    assert torch.equal(means[2], torch.full((6, 2), 2.0))
    assert torch.equal(means[0], torch.zeros(6, 2))


def test_constant_velocity_extrapolates_the_true_velocity():
    boxes = torch.zeros(1, 2, 9)
    boxes[0, 0, 7] = 2.0  # vx = 2 m/s: at 0.5 s steps x = 1, 2, 3, ...
    fut = torch.zeros(1, 2, 12, 2)
    fut[0, 0, :, 0] = torch.arange(1, 13) * 1.0 + 0.5  # always 0.5 m ahead of the prediction
    fut_mask = torch.zeros(1, 2, 12)
    fut_mask[0, 0, :4] = 1  # four valid steps
    val = {
        "gt_boxes": boxes,
        "agent_mask": torch.tensor([[True, False]]),
        "agent_fut_traj": fut,
        "agent_fut_mask": fut_mask,
    }
    out = constant_velocity_motion(val)
    assert math.isclose(out["motion_cv_ade"], 0.5, rel_tol=1e-6)
    assert math.isclose(out["motion_cv_fde"], 0.5, rel_tol=1e-6)


def test_baselines_command_reports_every_baseline(small_dataroot, tmp_path):
    report = main(
        [
            "baselines",
            f"--dataroot={small_dataroot}",
            "--version=v1.0-mini",
            "--val-scenes=1",
            f"--cache-dir={tmp_path}",
            f"--out={tmp_path / 'b.json'}",
        ]
    )
    # four-sample scenes: no 3 s future exists, so only the 1 s values are defined
    for key in ("command_mean_plan_l2_1s", "blind_plan_l2_1s", "motion_cv_ade"):
        assert math.isfinite(report[key])
    assert math.isnan(report["blind_plan_l2_3s"])
    assert (tmp_path / "b.json").is_file()
