"""MI-FGSM, APGD and restart selection against sequences computed by hand."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.adversary import PointBudget
from ma2t_pl.adversary.norms import Linf
from ma2t_pl.evaluation.apgd import apgd_ascent, checkpoints
from ma2t_pl.evaluation.objectives import Damage
from ma2t_pl.evaluation.square import square_fraction
from ma2t_pl.evaluation.white_box import ascend
from tests.evaluation.conftest import Recorder


def _quadratic(centre: torch.Tensor):
    """Per sample ``-||delta - centre||^2``: the ascent direction is towards ``centre``."""
    return lambda delta: -((delta - centre) ** 2).flatten(1).sum(1)


def _clean_damage(b: int) -> Damage:
    return Damage(torch.full((b,), -1e9), torch.zeros(b))


def test_mifgsm_accumulates_the_l1_normalised_gradient():
    # Two pixels, centre (0.18, -0.05), step 0.1 from 0. By hand: g0 = (0.36, -0.1) -> v =
    # (0.783, -0.217) -> d1 = (0.1, -0.1); g1 = (0.16, 0.1) -> v = (1.398, 0.168) -> d2 = (0.2, 0);
    # g2 = (-0.04, -0.1) -> v = (1.112, -0.546) -> d3 = (0.3, -0.1), where plain PGD would step
    # back to (0.1, -0.1).
    clean = torch.full((1, 1, 1, 1, 2), 0.5)
    rec = Recorder(_quadratic(torch.tensor([0.18, -0.05]).view(1, 1, 1, 1, 2)))
    worst, evaluations = ascend(
        rec,
        clean,
        Linf(0.4, 0.1),
        steps=3,
        restarts=1,
        seed=0,
        clean_damage=_clean_damage(1),
        momentum=1.0,
        first_from_clean=True,
    )
    seen = [p.flatten().tolist() for p in rec.points]
    expected = [[0.0, 0.0], [0.1, -0.1], [0.2, 0.0], [0.3, -0.1]]
    assert seen == [pytest.approx(e, abs=1e-6) for e in expected]
    assert evaluations == 4
    # The best point seen is kept: (0.2, 0), objective -(0.02^2 + 0.05^2).
    assert worst.noise["img"].flatten().tolist() == pytest.approx([0.2, 0.0], abs=1e-6)


def test_apgd_checkpoints_follow_the_paper():
    assert checkpoints(100) == [22, 41, 57, 70, 80, 87, 93, 99]
    assert checkpoints(5) == [2, 3, 4]


def test_apgd_steps_momentum_and_halving_match_the_hand_sequence():
    # One pixel at 0.5, eps 0.4 (eta = 0.8), objective -(d - 0.15)^2, start 0, 5 steps,
    # checkpoints 2, 3, 4. By hand:
    # x1 = P(0 + 0.8) = 0.4; z = P(0.4 - 0.8) = -0.4, x2 = 0.4 - 0.6 + 0.25 * 0.4 = -0.1;
    # checkpoint 2: no increase in 2 steps (< 1.5) -> eta 0.4, back to best x = 0;
    # x3 = 0 + 0.75 * 0.4 + 0.25 * (0 - 0.4) = 0.2 (new best); checkpoint 3: 1 of 1 increased;
    # x4 = 0.2 + 0.75 * (-0.4) + 0.25 * 0.2 = -0.05; checkpoint 4: no increase -> eta 0.2, x = 0.2;
    # x5 = 0.2 + 0.75 * (0 - 0.2) + 0.25 * (0.2 - 0.2) = 0.05.
    clean = torch.full((1, 1, 1, 1, 1), 0.5)
    rec = Recorder(_quadratic(torch.tensor(0.15)))
    worst, evaluations = apgd_ascent(
        rec,
        clean,
        PointBudget("linf", 0.4),
        steps=5,
        restarts=1,
        seed=0,
        clean_damage=_clean_damage(1),
        start=torch.zeros_like(clean),
    )
    seen = [p.item() for p in rec.points]
    assert seen == pytest.approx([0.0, 0.4, -0.1, 0.2, -0.05, 0.05], abs=1e-6)
    assert evaluations == 6
    assert worst.noise["img"].item() == pytest.approx(0.2)
    assert worst.value.item() == pytest.approx(-(0.05**2))


def test_apgd_halves_only_the_samples_that_stall():
    # Sample 0 as above; sample 1 has its optimum beyond the ball (keeps increasing at x = eps
    # only on the first step, then stays at the boundary with equal values -> halved too), so
    # use a linear objective for sample 1: it never stops increasing until the boundary.
    clean = torch.full((2, 1, 1, 1, 1), 0.5)
    centre = torch.tensor([0.15, 10.0]).view(2, 1, 1, 1, 1)
    rec = Recorder(_quadratic(centre))
    apgd_ascent(
        rec,
        clean,
        PointBudget("linf", 0.4),
        steps=5,
        restarts=1,
        seed=0,
        clean_damage=_clean_damage(2),
        start=torch.zeros_like(clean),
    )
    sample1 = [p[1].item() for p in rec.points]
    # Sample 1 reaches the boundary at once and stays there.
    assert sample1 == pytest.approx([0.0, 0.4, 0.4, 0.4, 0.4, 0.4], abs=1e-6)
    assert [p[0].item() for p in rec.points] == pytest.approx(
        [0.0, 0.4, -0.1, 0.2, -0.05, 0.05], abs=1e-6
    )


def test_restarts_keep_the_worst_per_sample():
    # Random l-inf starts, one tiny step: which restart wins depends on where it started, and the
    # seed below makes the winners differ between the two samples.
    clean = torch.full((2, 1, 1, 1, 3), 0.5)
    centre = torch.tensor([[0.3, -0.3, 0.3], [-0.3, 0.3, -0.3]]).view(2, 1, 1, 1, 3)
    rec = Recorder(_quadratic(centre))
    worst, _ = ascend(
        rec, clean, Linf(0.4, 0.001), steps=1, restarts=4, seed=0, clean_damage=_clean_damage(2)
    )
    values = torch.stack(rec.values)  # [evaluations, B]
    best = values.argmax(dim=0)
    restart_of = best // 2  # each restart: one step evaluation and one final evaluation
    assert restart_of[0] != restart_of[1]
    for b in range(2):
        assert worst.value[b] == values[best[b], b]
        torch.testing.assert_close(worst.noise["img"][b], rec.points[best[b]][b])


def test_square_schedule_halves_p_at_the_papers_query_counts():
    assert square_fraction(0.8, 0, 10000) == 0.8
    assert square_fraction(0.8, 11, 10000) == 0.4
    assert square_fraction(0.8, 51, 10000) == 0.2
    assert square_fraction(0.8, 9999, 10000) == pytest.approx(0.8 / 512)
    assert square_fraction(0.8, 50, 100) == pytest.approx(0.8 / 2**7)  # 5000 of 10000


def test_step_rules_madry_and_the_papers():
    from ma2t_pl.adversary.schedules import default_steps, step_size

    assert default_steps("madry") == 10 and default_steps("paper") == 5
    assert step_size(8 / 255, 10, "madry") == pytest.approx(2 / 255)  # Madry: 2.5 eps / K
    assert step_size(8 / 255, 5, "paper") == pytest.approx(8 / 255 / 5)  # the paper: eps / K
    with pytest.raises(ValueError, match="step rule must be one of madry, paper"):
        step_size(1.0, 5, "eps")


@pytest.mark.parametrize(("rule", "factor"), [("madry", 2.5), ("paper", 1.0)])
def test_pgd_steps_follow_its_rule(rule, factor, analytic_model, analytic_batch):
    from ma2t_pl.evaluation.objectives import damage_evaluator
    from ma2t_pl.evaluation.white_box import pgd

    eps, steps = 0.04, 4
    out = pgd(analytic_model, analytic_batch, PointBudget("linf", eps), steps=steps, restarts=1,
              step_rule=rule, seed=0)  # fmt: skip
    evaluate = damage_evaluator(analytic_model, analytic_batch, "total")
    worst, _ = ascend(evaluate, analytic_batch["img"], Linf(eps, factor * eps / steps), steps, 1,
                      0, evaluate(None, False), first_from_clean=True)  # fmt: skip
    torch.testing.assert_close(out.adv_img - analytic_batch["img"], worst.noise["img"])


def test_training_keeps_the_papers_step_rule():
    from ma2t_pl.adversary import AdversaryConfig

    config = AdversaryConfig(points={"img": PointBudget("linf", 0.05)}, steps=5)
    assert config.norms()["img"].step_size == pytest.approx(0.05 / 5)
