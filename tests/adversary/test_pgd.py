"""The inner maximisation on a test-defined model: budgets, damage, objectives, side effects."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import AdversaryConfig, PointBudget, pgd_attack
from ma2t_pl.adversary.norms import L1, L2, Linf, per_sample_norm
from ma2t_pl.injection import NoiseInjector, declare_injection_points

WEIGHTS = {"track": 1.0, "motion": 0.7, "plan": 1.3}
NORM_EPS = {"linf": (0.05, 0.2), "l2": (0.5, 1.0), "l1": (3.0, 2.0)}  # (image eps, feature eps)


def budgets(norm: str) -> dict[str, PointBudget]:
    img_eps, feat_eps = NORM_EPS[norm]
    # Large steps push every point against its ball and the image against its range.
    return {
        "img": PointBudget(norm, img_eps, step_size=img_eps, l1_sparsity=0.1),
        "track_motion": PointBudget(norm, feat_eps, step_size=feat_eps, l1_sparsity=0.1),
        "track_plan": PointBudget(norm, feat_eps, step_size=feat_eps, l1_sparsity=0.1),
        "motion_plan": PointBudget(norm, feat_eps, step_size=feat_eps, l1_sparsity=0.1),
    }


def total_loss(model, batch, noise=None) -> float:
    model.eval()
    with torch.no_grad():
        losses = model(batch, noise=NoiseInjector(noise=noise or {}, requires_grad=False)).losses
    return float(sum(WEIGHTS[k] * v for k, v in losses.items()))


@pytest.mark.parametrize("norm", ["linf", "l2", "l1"])
@pytest.mark.parametrize("momentum", [0.0, 1.0])
def test_budget_and_pixel_range_hold_after_every_step(model, batch, norm, momentum):
    config = AdversaryConfig(points=budgets(norm), steps=4, momentum=momentum)
    seen = []

    def check(step, noise, clean):
        for name, delta in noise.items():
            size = per_sample_norm(delta, {"linf": float("inf"), "l2": 2, "l1": 1}[norm])
            assert (size <= config.points[name].eps * (1 + 1e-5)).all(), (step, name)
        pixels = clean["img"] + noise["img"]
        assert pixels.min() >= 0 and pixels.max() <= 1, step
        seen.append(step)

    pgd_attack(model, batch, config, WEIGHTS, on_step=check)
    assert seen == [0, 1, 2, 3]


@pytest.mark.parametrize("norm", ["linf", "l2", "l1"])
def test_attack_beats_clean_and_random_noise_of_the_same_size(model, batch, norm):
    torch.manual_seed(0)
    config = AdversaryConfig(points=budgets(norm), steps=5)
    result = pgd_attack(model, batch, config, WEIGHTS)
    attacked = total_loss(model, batch, result.noise)
    # Random noise scaled to the same per-sample norm as the attack's, clipped like it.
    p = {"linf": float("inf"), "l2": 2, "l1": 1}[norm]
    random = {}
    for name, delta in result.noise.items():
        r = torch.randn_like(delta)
        scale = per_sample_norm(delta, p) / per_sample_norm(r, p)
        random[name] = r * scale.reshape((-1,) + (1,) * (delta.dim() - 1))
    random["img"] = (batch["img"] + random["img"]).clamp(0, 1) - batch["img"]
    assert attacked > total_loss(model, batch) * 1.2
    assert attacked > total_loss(model, batch, random)


def test_first_forward_without_random_start_is_the_clean_loss(model, batch):
    config = AdversaryConfig(points=budgets("linf"), steps=3, random_start=False)
    result = pgd_attack(model, batch, config, WEIGHTS)
    assert result.objective_history[0] == pytest.approx(total_loss(model, batch))
    assert len(result.objective_history) == len(result.loss_history) == 3
    assert result.objective_history[-1] > result.objective_history[0]


def test_parameter_grads_and_requires_grad_flags_are_untouched(model, batch):
    model.track_head.weight.grad = torch.full_like(model.track_head.weight, 0.5)
    model.plan.requires_grad_(False)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    pgd_attack(model, batch, AdversaryConfig(points=budgets("linf"), steps=2), WEIGHTS)
    for name, param in model.named_parameters():
        assert param.requires_grad == flags[name], name
        if name == "track_head.weight":
            assert torch.equal(param.grad, torch.full_like(param, 0.5))
        else:
            assert param.grad is None, name


def test_returned_noise_is_detached(model, batch):
    result = pgd_attack(model, batch, AdversaryConfig(points=budgets("l2"), steps=2), WEIGHTS)
    assert set(result.noise) == set(budgets("l2"))
    assert all(not d.requires_grad and d.grad_fn is None for d in result.noise.values())


def test_zero_weights_silence_a_module(model, batch):
    """The total objective follows the weights: the image noise from track alone is the
    sub-loss noise of the image point (track is the image's nearest downstream loss)."""
    points = {"img": PointBudget("linf", 0.05)}
    only_track = AdversaryConfig(points=points, steps=3, random_start=False)
    sub = AdversaryConfig(points=points, steps=3, random_start=False, objective="sub_loss")
    a = pgd_attack(model, batch, only_track, {"track": 1.0, "motion": 0.0, "plan": 0.0})
    b = pgd_attack(model, batch, sub, WEIGHTS)
    c = pgd_attack(model, batch, only_track, WEIGHTS)
    assert torch.equal(a.noise["img"], b.noise["img"])
    assert not torch.equal(a.noise["img"], c.noise["img"])


def test_sub_loss_moves_each_point_on_its_own_loss(model, batch):
    sub = AdversaryConfig(points=budgets("linf"), steps=1, random_start=False, objective="sub_loss")
    result = pgd_attack(model, batch, sub, WEIGHTS)
    # One step from zero: track_motion's noise is the sign of d(motion loss)/d(noise).
    delta = torch.zeros(4, 8, requires_grad=True)
    model.eval()
    losses = model(batch, noise=NoiseInjector({"track_motion"}, noise={"track_motion": delta}))
    (grad,) = torch.autograd.grad(losses.losses["motion"], [delta])
    assert torch.equal(result.noise["track_motion"], 0.2 * torch.sign(grad))


def test_plan_objective_equals_total_with_plan_weight_only(model, batch):
    plan = AdversaryConfig(points=budgets("l2"), steps=3, random_start=False, objective="plan")
    total = AdversaryConfig(points=budgets("l2"), steps=3, random_start=False)
    a = pgd_attack(model, batch, plan, WEIGHTS)
    b = pgd_attack(model, batch, total, {"track": 0.0, "motion": 0.0, "plan": 1.0})
    for name in a.noise:
        assert torch.allclose(a.noise[name], b.noise[name])


def test_keep_best_returns_the_highest_scored_noise(model, batch):
    config = AdversaryConfig(points=budgets("linf"), steps=3, keep_best=True)
    result = pgd_attack(model, batch, config, WEIGHTS)
    assert len(result.objective_history) == 4
    assert total_loss(model, batch, result.noise) == pytest.approx(max(result.objective_history))


def test_missing_weight_and_unreached_point_are_reported(model, batch, foreign_model):
    config = AdversaryConfig(points=budgets("linf"), steps=1)
    with pytest.raises(KeyError, match="no weight for module loss"):
        pgd_attack(model, batch, config, {"track": 1.0})
    foreign = AdversaryConfig(points={"enc_in": PointBudget("linf", 0.1)}, steps=1)
    foreign_batch = {"x": torch.randn(2, 5), "y": torch.randn(2, 2)}
    with pytest.raises(RuntimeError, match="never passed through them"):
        pgd_attack(foreign_model, foreign_batch, foreign)


def test_bring_your_own_model_with_declared_points(foreign_model, foreign_batch):
    handles = declare_injection_points(foreign_model, {"enc_in": "encoder", "head_in": "head"})
    config = AdversaryConfig(
        points={"enc_in": PointBudget("linf", 0.3), "head_in": PointBudget("l2", 0.5)}, steps=5
    )
    clean = float(foreign_model(foreign_batch).losses["plan"].detach())
    result = pgd_attack(foreign_model, foreign_batch, config)
    attacked = (
        foreign_model(foreign_batch, noise=NoiseInjector(noise=result.noise))
        .losses["plan"]
        .detach()
    )
    for handle in handles:
        handle.remove()
    assert result.noise["enc_in"].shape == (4, 5) and result.noise["head_in"].shape == (4, 6)
    assert float(attacked) > clean


def test_attack_runs_under_no_grad_but_not_inference_mode(model, batch):
    config = AdversaryConfig(points=budgets("linf"), steps=1)
    with torch.no_grad():
        assert pgd_attack(model, batch, config, WEIGHTS).noise["img"].abs().max() > 0
    with torch.inference_mode(), pytest.raises(RuntimeError, match="inference_mode=False"):
        pgd_attack(model, batch, config, WEIGHTS)


def test_norm_objects_in_config_match_budgets():
    config = AdversaryConfig(points=budgets("linf") | {"x": PointBudget("l1", 1.0)}, steps=5)
    norms = config.norms()
    assert norms["img"] == Linf(0.05, 0.05) and norms["x"] == L1(1.0, 0.2)
    assert AdversaryConfig(points={"y": PointBudget("l2", 1.0)}).norms()["y"] == L2(1.0, 0.2)
