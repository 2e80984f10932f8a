"""Attack mode: BatchNorm/dropout in eval by default, every flag restored afterwards."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import AdversaryConfig, PointBudget, attack_mode, pgd_attack

POINTS = {"img": PointBudget("linf", 0.05), "track_motion": PointBudget("linf", 0.1)}


def bn_stats(model):
    bn = model.backbone[1]
    return bn.running_mean.clone(), bn.running_var.clone(), int(bn.num_batches_tracked)


def test_eval_attack_mode_leaves_batchnorm_statistics_alone(model, batch):
    model.train()
    before = bn_stats(model)
    pgd_attack(model, batch, AdversaryConfig(points=POINTS, steps=3))
    after = bn_stats(model)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
    assert before[2] == after[2]


def test_train_attack_mode_lets_batchnorm_update(model, batch):
    model.train()
    before = bn_stats(model)
    pgd_attack(model, batch, AdversaryConfig(points=POINTS, steps=3, bn_mode="train"))
    assert bn_stats(model)[2] == before[2] + 3


def test_modes_and_flags_are_restored_even_on_error(model):
    model.train()
    model.motion.eval()  # a submodule the user froze in eval mode stays so
    model.track.requires_grad_(False)
    with pytest.raises(RuntimeError, match="boom"), attack_mode(model) as m:
        assert not any(sub.training for sub in m.modules())
        model.track.requires_grad_(True)  # a forward that flips flags is undone too
        raise RuntimeError("boom")
    assert model.training and model.backbone.training and not model.motion.training
    assert not model.track.weight.requires_grad and model.plan.weight.requires_grad


def test_dropout_is_off_in_eval_attack_mode(model, batch):
    model.train()
    config = AdversaryConfig(points=POINTS, steps=1, random_start=False)
    a = pgd_attack(model, batch, config)
    b = pgd_attack(model, batch, config)
    assert all(torch.equal(a.noise[n], b.noise[n]) for n in POINTS)
