"""``ma2t attack uap``: the universal perturbation keeps its budget, hurts the surrogate's plans on
held-out frames more than random noise of the same budget, and the same seed writes the same file."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from datamodules.datamodule import NuScenesDataModule
from ma2t_pl.adversary import PointBudget
from ma2t_pl.checkpoints import load_model
from ma2t_pl.cli import main
from ma2t_pl.evaluation.threat import default_image_eps
from ma2t_pl.evaluation.universal import (
    load_uap,
    mean_plan_l2,
    objective_per_sample,
    random_perturbation,
)
from tests.conftest import SMALL_IMAGE_SIZE
from tests.tiny_checkpoint import TINY, write_tiny_checkpoint

SHAPE = (6, 3, SMALL_IMAGE_SIZE[1], SMALL_IMAGE_SIZE[0])


@pytest.fixture(scope="module")
def surrogate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("uap"), SMALL_IMAGE_SIZE)


def learn(surrogate, root: Path, out: Path, *extra: str, cache: Path | None = None) -> Path:
    ckpt, config = surrogate
    cache = cache or out.parent / "cache"
    main(
        [
            "attack", "uap", "--ckpt", str(ckpt), "--config", str(config),
            "--dataroot", str(root), "--version", "v1.0-mini", "--val-scenes", "1",
            "--cache-dir", str(cache), "--steps", "12", "--batch-size", "2",
            "--no-progress", "--out", str(out), *extra,
        ]
    )  # fmt: skip
    return out


@pytest.mark.parametrize("norm", ["linf", pytest.param("l2", marks=pytest.mark.slow)])
def test_the_uap_keeps_its_budget_and_beats_random_noise_on_held_out_frames(
    surrogate, small_dataroot: Path, tmp_path: Path, norm: str
):
    path = learn(surrogate, small_dataroot, tmp_path / f"uap_{norm}.pt", "--norm", norm)
    uap = load_uap(path, SHAPE)
    eps = default_image_eps(norm, SHAPE)
    assert uap.norm == norm and uap.eps == pytest.approx(eps)
    p = math.inf if norm == "linf" else 2.0
    assert torch.linalg.vector_norm(uap.delta.flatten(), ord=p) <= eps * (1 + 1e-6)
    assert uap.delta.abs().max() > 0
    ckpt = surrogate[0]
    assert uap.surrogate["checkpoint"] == str(ckpt.resolve())
    assert len(uap.surrogate["sha256"]) == 64
    assert uap.data["split"] == "train" and uap.data["samples"] == 4
    assert uap.settings["objective"] == "plan_l2" and uap.settings["seed"] == 0

    # on the held-out scene, recomputed here from the file's perturbation
    model = load_model(ckpt, "ma2t_pl.models.UniADMini", TINY)
    dm = NuScenesDataModule(
        dataroot=str(small_dataroot), version="v1.0-mini", image_size=SMALL_IMAGE_SIZE,
        val_scenes=1, batch_size=2, num_workers=0, cache_dir=str(tmp_path / "cache"),
    )  # fmt: skip
    dm.setup("fit")
    clean, n = mean_plan_l2(model, dm.val_dataloader(), None)
    noise = random_perturbation(SHAPE, PointBudget(norm, uap.eps), seed=0)
    assert torch.linalg.vector_norm(noise.flatten(), ord=p) == pytest.approx(eps, rel=1e-5)
    random_l2, _ = mean_plan_l2(model, dm.val_dataloader(), noise)
    attacked, _ = mean_plan_l2(model, dm.val_dataloader(), uap.delta)
    assert n == 4
    assert attacked > random_l2 and attacked > clean
    assert uap.held_out["uap"] == pytest.approx(attacked)
    assert uap.held_out["random"] == pytest.approx(random_l2)


def test_the_same_seed_writes_the_same_file(surrogate, small_dataroot: Path, tmp_path: Path):
    cache = tmp_path / "cache"
    short = ("--steps", "4")  # two passes over the 4 training frames: the order matters
    a = learn(
        surrogate, small_dataroot, tmp_path / "a" / "uap.pt", *short, "--seed", "3", cache=cache
    )
    b = learn(
        surrogate, small_dataroot, tmp_path / "b" / "uap.pt", *short, "--seed", "3", cache=cache
    )
    assert a.read_bytes() == b.read_bytes()
    c = learn(
        surrogate, small_dataroot, tmp_path / "c" / "uap.pt", *short, "--seed", "4", cache=cache
    )
    assert not torch.equal(load_uap(a).delta, load_uap(c).delta)


def test_the_collision_objective_is_each_samples_own_and_rises_inside_a_box():
    # one road user 2 m wide, 4 m long, standing 6 m ahead; sample 0 plans through it
    steps = 6
    batch = {
        "agent_mask": torch.ones(2, 1, dtype=torch.bool),
        "agent_fut_traj": torch.tensor([0.0, 6.0]).expand(2, 1, 12, 2).clone(),
        "agent_fut_yaw": torch.zeros(2, 1, 12),
        "agent_fut_mask": torch.ones(2, 1, 12),
        "ego_fut_mask": torch.ones(2, steps),
        "gt_boxes": torch.tensor([0.0, 6.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]).expand(2, 1, 9),
    }
    ahead = torch.stack([torch.zeros(steps), torch.linspace(2.0, 12.0, steps)], dim=-1)
    aside = ahead + torch.tensor([8.0, 0.0])
    plan = torch.stack([ahead, aside]).requires_grad_(True)
    value = objective_per_sample("collision", plan, batch)
    assert value.shape == (2,) and value[0] > 0 and value[1] == 0
    alone = objective_per_sample("collision", plan[:1], {k: v[:1] for k, v in batch.items()})
    assert torch.allclose(value[:1], alone)  # no batch-level normaliser couples the samples
    (grad,) = torch.autograd.grad(value.sum(), plan)
    assert grad[0].abs().sum() > 0 and grad[1].abs().sum() == 0
