"""The trivial baselines against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from datamodules.datamodule import NuScenesDataModule
from ma2t_pl.baselines import (
    PLAN_KEYS,
    BlindPlanner,
    blind_planner_report,
    command_mean_planner,
    constant_velocity_motion,
    fit_blind_planner,
    gather,
    holdout_split,
    mean_waypoint_l2,
    plan_l2_at_steps,
    select_blind_steps,
)
from ma2t_pl.cli import main
from ma2t_pl.models.layers import kinematic_prior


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


def _planning_data(scenes: int, per_scene: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    """Ego status -> a future that depends on it (speed along x) plus noise to overfit on."""
    g = torch.Generator().manual_seed(seed)
    n = scenes * per_scene
    status = torch.rand(n, 4, generator=g) * 5
    t = torch.arange(1, 7) / 2
    traj = torch.zeros(n, 6, 2)
    traj[..., 0] = status[:, :1] * t + torch.randn(n, 6, generator=g)
    return {
        "ego_status": status,
        "command": torch.randint(0, 3, (n,), generator=g),
        "ego_fut_traj": traj,
        "ego_fut_mask": torch.ones(n, 6),
        "scene_index": torch.arange(scenes).repeat_interleave(per_scene),
    }


def test_holdout_split_keeps_every_scene_whole():
    train = _planning_data(10)
    fit, held = holdout_split(train)
    assert set(held["scene_index"].tolist()) == {0, 5}  # every fifth scene
    assert not set(fit["scene_index"].tolist()) & {0, 5}
    assert len(fit["scene_index"]) + len(held["scene_index"]) == 80
    assert holdout_split(_planning_data(1)) is None


def test_blind_steps_are_the_minimum_of_the_held_out_curve():
    train = _planning_data(10)
    steps = select_blind_steps(train, seed=0, max_steps=600, eval_every=50)
    fit, held = holdout_split(train)
    _, curve = fit_blind_planner(fit, 600, 0, holdout=held, eval_every=50)
    assert [s for s, _ in curve] == list(range(50, 601, 50))
    assert steps == min(curve, key=lambda c: c[1])[0]
    # one training scene: nothing to hold out, the full length
    assert select_blind_steps(_planning_data(1), seed=0, max_steps=600) == 600


def test_blind_planner_fits_the_mean_displacement_not_the_squared_error():
    # one input, nine futures at the origin and one 100 m off: the mean displacement is least
    # at the origin (the geometric median), a squared-error fit would sit at 10 m
    n = 10
    traj = torch.zeros(n, 6, 2)
    traj[0, :, 0] = 100.0
    data = {
        "ego_status": torch.ones(n, 4),
        "command": torch.full((n,), 2),
        "ego_fut_traj": traj,
        "ego_fut_mask": torch.ones(n, 6),
    }
    model, _ = fit_blind_planner(data, steps=1500, seed=0)
    assert model.plan(data).abs().max() < 1.0


def test_blind_planner_on_the_prior_starts_at_the_kinematic_rollout():
    status = torch.tensor([[8.0, -2.0, 0.4, 0.05], [0.0, 0.0, 0.0, 0.0]])
    planner = BlindPlanner(4, prior=True)
    planner.status_mean, planner.status_std = torch.full((4,), 0.5), torch.full((4,), 2.0)
    for p in planner.net.parameters():
        torch.nn.init.zeros_(p)
    x = (status - planner.status_mean) / planner.status_std
    plan = planner(x, torch.tensor([2, 2]))
    assert torch.allclose(plan, kinematic_prior(status, 6), atol=1e-6)
    assert plan[0, -1, 1] < 8.0 * 3.0  # braking at 2 m/s^2: short of constant speed
    with pytest.raises(ValueError, match="status_dim=3"):
        BlindPlanner(3, prior=True)


def test_blind_planner_on_the_prior_fits_a_kinematic_future_better():
    # futures that are exactly the ego status's rollout: the residual planner has nothing left to
    # learn, the plain MLP must learn the rollout itself
    g = torch.Generator().manual_seed(0)
    n = 64
    status = torch.stack(
        [torch.rand(n, generator=g) * 12, torch.randn(n, generator=g), torch.zeros(n),
         torch.randn(n, generator=g) * 0.1], dim=1,
    )  # fmt: skip
    data = {
        "ego_status": status,
        "command": torch.full((n,), 2),
        "ego_fut_traj": kinematic_prior(status, 6),
        "ego_fut_mask": torch.ones(n, 6),
    }
    plain, _ = fit_blind_planner(data, steps=300, seed=0)
    prior, _ = fit_blind_planner(data, steps=300, seed=0, prior=True)
    assert mean_waypoint_l2(prior, data) < 0.5 * mean_waypoint_l2(plain, data)


def test_blind_report_is_the_mean_over_seeds():
    train, val = _planning_data(5), _planning_data(2, seed=1)
    report = blind_planner_report(train, val, seeds=(0, 1), max_steps=600)
    per_seed = [report["blind_seed0_plan_l2_avg"], report["blind_seed1_plan_l2_avg"]]
    assert report["blind_plan_l2_avg"] == pytest.approx(sum(per_seed) / 2)
    assert all(report[f"blind_seed{s}_steps"] % 100 == 0 for s in (0, 1))
    prior = blind_planner_report(train, val, seeds=(0,), max_steps=300, prior=True)
    assert set(prior) == {k.replace("blind_", "blind_prior_") for k in report} - {
        "blind_prior_seed1_steps",
        "blind_prior_seed1_plan_l2_avg",
    }


def test_baselines_command_reports_every_baseline(small_dataroot, tmp_path):
    report = main(
        [
            "baselines",
            f"--dataroot={small_dataroot}",
            "--version=v1.0-mini",
            "--val-scenes=1",
            f"--cache-dir={tmp_path}",
            f"--out={tmp_path / 'b.json'}",
            "--blind-max-steps=300",
        ]
    )
    # four-sample scenes: no 3 s future exists, so only the 1 s values are defined
    for key in ("command_mean_plan_l2_1s", "blind_plan_l2_1s", "blind_prior_plan_l2_1s",
                "motion_cv_ade"):  # fmt: skip
        assert math.isfinite(report[key])
    assert math.isnan(report["blind_plan_l2_3s"])
    assert (tmp_path / "b.json").is_file()


def test_baselines_on_the_first_val_samples_judge_exactly_those(small_dataroot, tmp_path):
    args = [
        "baselines",
        f"--dataroot={small_dataroot}",
        "--version=v1.0-mini",
        "--val-scenes=1",
        f"--cache-dir={tmp_path}",
        "--blind-max-steps=100",
    ]
    whole, first = main(args), main([*args, "--val-samples=1"])
    # the command-mean planner is fitted on the training split only, so its error on the first
    # sample is its alone and differs from the whole split's
    dm = NuScenesDataModule(
        dataroot=small_dataroot, version="v1.0-mini", val_scenes=1, cache_dir=tmp_path
    )
    dm.setup("fit")
    train = gather(dm.train_dataloader(), PLAN_KEYS)
    val = {k: v[:1] for k, v in gather(dm.val_dataloader(), PLAN_KEYS).items()}
    expected = plan_l2_at_steps(
        command_mean_planner(train)[val["command"]], val["ego_fut_traj"], val["ego_fut_mask"]
    )
    assert first["command_mean_plan_l2_1s"] == pytest.approx(expected["plan_l2_1s"])
    assert first["command_mean_plan_l2_1s"] != whole["command_mean_plan_l2_1s"]


def test_baselines_command_refuses_more_val_samples_than_the_split(
    small_dataroot, tmp_path, capsys
):
    with pytest.raises(SystemExit):
        main(
            [
                "baselines",
                f"--dataroot={small_dataroot}",
                "--version=v1.0-mini",
                "--val-scenes=1",
                f"--cache-dir={tmp_path}",
                "--val-samples=999",
            ]
        )
    assert "--val-samples must be in 1.." in capsys.readouterr().err


def test_baselines_command_refuses_too_few_blind_steps(capsys):
    with pytest.raises(SystemExit):
        main(["baselines", "--blind-max-steps=50"])
    assert "--blind-max-steps must be >= 100" in capsys.readouterr().err


def test_a_feature_constant_in_training_is_centred_not_blown_up():
    # the second input is always 1 in training (e.g. a privileged slot that is always filled);
    # a val sample with 0 there must stay a modest input, not -1e6 after standardising
    n = 10
    status = torch.stack([torch.linspace(0, 9, n), torch.ones(n)], dim=1)
    traj = status[:, :1, None].expand(n, 6, 2).clone()
    data = {
        "ego_status": status,
        "command": torch.full((n,), 2),
        "ego_fut_traj": traj,
        "ego_fut_mask": torch.ones(n, 6),
    }
    model, _ = fit_blind_planner(data, steps=300, seed=0)
    probe = {"ego_status": torch.tensor([[4.0, 0.0]]), "command": torch.tensor([2])}
    assert model.plan(probe).abs().max() < 50.0


def test_a_saved_blind_planner_on_the_prior_loads_as_one(tmp_path):
    from ma2t_pl.closed_loop.policies import load_blind_planner, save_blind_planner

    data = _planning_data(3)
    planner, _ = fit_blind_planner(data, steps=50, seed=0, prior=True)
    save_blind_planner(planner, tmp_path / "blind.pt", steps=50)
    loaded = load_blind_planner(tmp_path / "blind.pt")
    assert loaded.prior
    assert torch.equal(loaded.plan(data), planner.plan(data))


def test_the_reference_planners_are_fitted_and_judged_on_the_models_split():
    # a blind planner fitted on other training scenes and judged on other val scenes than the
    # models' is no reference for them: every --val-scenes default is the DataModule's
    import inspect

    from ma2t_pl.cli import baselines_parser
    from ma2t_pl.closed_loop.cli import closed_loop_parser

    models_split = inspect.signature(NuScenesDataModule).parameters["val_scenes"].default
    assert baselines_parser().parse_args([]).val_scenes == models_split
    assert closed_loop_parser().parse_args(["--out", "x"]).val_scenes == models_split
