"""Free training's carried noise: one step per training backward, inside every ball, and
stronger than the clean loss after a few replays."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import AdversaryConfig
from ma2t_pl.adversary.free import FreeNoise
from ma2t_pl.adversary.norms import per_sample_norm
from ma2t_pl.training_step import step_losses
from tests.adversary.test_pgd import WEIGHTS, total_loss
from tests.adversary.test_schedules import no_step_budgets

P = {"linf": float("inf"), "l2": 2, "l1": 1}


def replay(model, batch, cfg, free, times):
    for _ in range(times):
        total = step_losses(model, batch, WEIGHTS, cfg, free=free).total
        model.zero_grad()
        total.backward()
        free.ascend()


@pytest.mark.parametrize("norm", ["linf", "l2", "l1"])
def test_carried_noise_stays_in_every_ball_and_beats_the_clean_loss(model, batch, norm):
    cfg = AdversaryConfig(points=no_step_budgets(norm), schedule="free", replays=4)
    free = FreeNoise(cfg, model)
    for replays in range(1, 5):
        replay(model, batch, cfg, free, 1)
        assert free.steps == replays
        for name, delta in free.carried.items():
            assert (per_sample_norm(delta, P[norm]) <= cfg.points[name].eps * (1 + 1e-5)).all()
        pixels = batch["img"] + free.carried["img"]
        assert pixels.min() >= 0 and pixels.max() <= 1
    assert total_loss(model, batch, free.carried) > total_loss(model, batch)


def test_the_step_is_eps_along_the_training_gradient(model, batch):
    cfg = AdversaryConfig(points=no_step_budgets("linf"), schedule="free")
    free = FreeNoise(cfg, model)
    model.eval()  # no dropout: the gradient below is the one the step used
    injector = free.injector()
    total = sum(WEIGHTS[k] * v for k, v in model(batch, noise=injector).losses.items())
    total.backward()
    grad = injector.noise["track_motion"].grad.clone()
    free.ascend()
    eps = cfg.points["track_motion"].eps
    assert torch.equal(free.carried["track_motion"], (eps * grad.sign()).clamp(-eps, eps))


def test_a_smaller_next_batch_gets_the_carried_noise_cut_to_its_size(model, batch):
    cfg = AdversaryConfig(points=no_step_budgets("linf"), schedule="free")
    free = FreeNoise(cfg, model)
    replay(model, batch, cfg, free, 1)
    small = {k: v[:2] for k, v in batch.items()}
    injector = free.injector()
    model(small, noise=injector)
    assert torch.equal(injector.noise["track_motion"], free.carried["track_motion"][:2])


def test_a_skipped_backward_leaves_the_noise_alone(model, batch):
    cfg = AdversaryConfig(points=no_step_budgets("linf"), schedule="free")
    free = FreeNoise(cfg, model)
    replay(model, batch, cfg, free, 1)
    before = {k: v.clone() for k, v in free.carried.items()}
    step_losses(model, batch, WEIGHTS, cfg, free=free)  # forward only, as a skipped step
    free.ascend()
    assert all(torch.equal(before[k], free.carried[k]) for k in before)
