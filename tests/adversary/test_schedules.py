"""Inner-loop schedules: PGD stays the paper's loop, FGSM-RS is one 1.25 eps step from a random
start; both keep every point in its ball and raise the training objective over the clean one."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import AdversaryConfig, PointBudget, pgd_attack
from ma2t_pl.adversary.norms import Linf, per_sample_norm
from ma2t_pl.injection import NoiseInjector
from tests.adversary.test_pgd import WEIGHTS, budgets, total_loss

P = {"linf": float("inf"), "l2": 2, "l1": 1}


def no_step_budgets(norm: str) -> dict[str, PointBudget]:
    """The test budgets without their explicit steps, so that the schedule picks the step."""
    return {
        name: PointBudget(norm, b.eps, l1_sparsity=b.l1_sparsity)
        for name, b in budgets(norm).items()
    }


def reference_linf_pgd(model, batch, eps: dict[str, float], steps: int) -> dict[str, torch.Tensor]:
    """The paper's PGD-linf written out: uniform start, ``steps`` sign steps of eps / steps,
    clamp to the cube, keep the pixels in [0, 1]; BatchNorm and dropout in eval mode."""
    model.eval()

    def start(name, x):
        delta = (torch.rand_like(x) * 2 - 1) * eps[name]
        return (x + delta).clamp(0, 1) - x if name == "img" else delta

    noise: dict[str, torch.Tensor] = {}
    for _ in range(steps):
        injector = NoiseInjector(set(eps), noise=noise, init=start)
        losses = model(batch, noise=injector).losses
        total = sum(WEIGHTS[k] * v for k, v in losses.items())
        names = list(injector.noise)
        grads = torch.autograd.grad(total, [injector.noise[n] for n in names])
        noise = {}
        for name, grad in zip(names, grads, strict=True):
            delta = injector.noise[name].detach() + eps[name] / steps * grad.sign()
            delta = delta.clamp(-eps[name], eps[name])
            if name == "img":
                delta = (injector.clean[name] + delta).clamp(0, 1) - injector.clean[name]
            noise[name] = delta.requires_grad_(True)
    return {name: delta.detach() for name, delta in noise.items()}


def test_pgd_schedule_is_the_papers_loop_bit_for_bit(model, batch):
    config = AdversaryConfig(points=no_step_budgets("linf"), steps=4, schedule="pgd")
    eps = {name: b.eps for name, b in config.points.items()}
    torch.manual_seed(3)
    expected = reference_linf_pgd(model, batch, eps, steps=4)
    torch.manual_seed(3)
    got = pgd_attack(model, batch, config, WEIGHTS).noise
    assert set(got) == set(expected)
    for name in expected:
        assert torch.equal(got[name], expected[name]), name


def test_pgd_is_the_default_schedule():
    config = AdversaryConfig(points={"img": PointBudget("linf", 0.1)}, steps=5)
    assert config.schedule == "pgd" and config.inner_steps == 5
    assert config.norms()["img"] == Linf(0.1, 0.1 / 5)


@pytest.mark.parametrize("norm", ["linf", "l2", "l1"])
def test_fgsm_rs_is_one_step_of_one_and_a_quarter_eps_inside_every_ball(model, batch, norm):
    config = AdversaryConfig(points=no_step_budgets(norm), steps=5, schedule="fgsm_rs")
    assert config.inner_steps == 1
    for name, n in config.norms().items():
        assert n.step_size == pytest.approx(1.25 * config.points[name].eps)
    seen = []

    def check(step, noise, clean):
        for name, delta in noise.items():
            assert (per_sample_norm(delta, P[norm]) <= config.points[name].eps * (1 + 1e-5)).all()
        pixels = clean["img"] + noise["img"]
        assert pixels.min() >= 0 and pixels.max() <= 1
        seen.append(step)

    torch.manual_seed(0)
    result = pgd_attack(model, batch, config, WEIGHTS, on_step=check)
    assert seen == [0] and len(result.objective_history) == 1
    assert total_loss(model, batch, result.noise) > total_loss(model, batch)


def test_fgsm_rs_step_factor_and_an_explicit_step_size():
    points = {"a": PointBudget("linf", 0.2), "b": PointBudget("linf", 0.2, step_size=0.05)}
    config = AdversaryConfig(points=points, schedule="fgsm_rs", step_factor=2.0)
    assert config.norms() == {"a": Linf(0.2, 0.4), "b": Linf(0.2, 0.05)}


def test_fgsm_rs_linf_noise_sits_on_the_cube_where_the_gradient_is_not_small(model, batch):
    # a 1.25 eps step from anywhere in [-eps, eps] crosses the cube's face: most coordinates of
    # the feature noise end on +-eps, which a random start alone almost never gives
    config = AdversaryConfig(points=no_step_budgets("linf"), schedule="fgsm_rs")
    torch.manual_seed(0)
    delta = pgd_attack(model, batch, config, WEIGHTS).noise["track_motion"]
    eps = config.points["track_motion"].eps
    assert (delta.abs() >= eps * (1 - 1e-6)).float().mean() > 0.5


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"schedule": "atta"}, "AdversaryConfig.schedule must be one of pgd, fgsm_rs"),
        ({"step_factor": 0.0}, "AdversaryConfig.step_factor"),
        ({"replays": 0}, "AdversaryConfig.replays"),
        ({"replays": 2.0}, "AdversaryConfig.replays"),
        ({"warm_memory_gb": -1}, "AdversaryConfig.warm_memory_gb"),
        ({"schedule": "fgsm_rs", "random_start": False}, "needs random_start: true"),
        ({"schedule": "free", "momentum": 1.0}, r"schedule='free'.*momentum=1.0"),
        ({"schedule": "free", "objective": "plan"}, r"schedule='free'.*objective='plan'"),
        ({"schedule": "free", "keep_best": True}, r"schedule='free'.*keep_best=True"),
    ],
)
def test_bad_schedule_settings_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AdversaryConfig(points={"img": PointBudget("linf", 0.1)}, **kwargs)


def test_pgd_attack_refuses_the_free_schedule(model, batch):
    config = AdversaryConfig(points=no_step_budgets("linf"), schedule="free")
    with pytest.raises(ValueError, match="has no inner loop"):
        pgd_attack(model, batch, config, WEIGHTS)
