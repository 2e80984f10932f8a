"""The norm objects: exact projections, steps of the right length, random starts in the ball."""

from __future__ import annotations

import math

import pytest
import torch

from ma2t_pl.adversary.norms import L1, L2, Linf, per_sample_norm, project_l1_ball


def l1_projection_by_bisection(v: torch.Tensor, eps: float) -> torch.Tensor:
    """Reference: theta solves sum(max(|v| - theta, 0)) = eps, found by bisection to 1e-12."""
    out = []
    for row in v.reshape(v.shape[0], -1).double():
        if row.abs().sum() <= eps:
            out.append(row)
            continue
        lo, hi = 0.0, float(row.abs().max())
        while hi - lo > 1e-12:
            mid = (lo + hi) / 2
            if float((row.abs() - mid).clamp(min=0).sum()) > eps:
                lo = mid
            else:
                hi = mid
        out.append(torch.sign(row) * (row.abs() - (lo + hi) / 2).clamp(min=0))
    return torch.stack(out).reshape(v.shape)


def test_l1_projection_matches_bisection_reference():
    torch.manual_seed(0)
    v = torch.randn(8, 3, 7, dtype=torch.float64) * torch.logspace(-1, 1, 8).reshape(8, 1, 1)
    eps = 2.5
    assert torch.allclose(project_l1_ball(v, eps), l1_projection_by_bisection(v, eps), atol=1e-7)


def test_l1_projection_keeps_inside_and_lands_on_sphere():
    torch.manual_seed(1)
    inside = torch.randn(5, 10, dtype=torch.float64)
    inside = inside / per_sample_norm(inside, 1).unsqueeze(1) * 0.9
    assert torch.equal(project_l1_ball(inside, 1.0), inside)
    outside = torch.randn(5, 10, dtype=torch.float64) * 3
    projected = project_l1_ball(outside, 1.0)
    assert torch.allclose(per_sample_norm(projected, 1), torch.ones(5, dtype=torch.float64))


def test_l1_projection_is_closest_feasible_point():
    torch.manual_seed(2)
    v = torch.randn(1, 12, dtype=torch.float64) * 2
    p = project_l1_ball(v, 1.5)
    # Random feasible points: random directions scaled to random radii inside the ball.
    cand = torch.randn(2000, 12, dtype=torch.float64)
    cand = cand / per_sample_norm(cand, 1).unsqueeze(1) * torch.rand(2000, 1) * 1.5
    assert float((v - p).norm()) <= float((v - cand).norm(dim=1).min())


def test_l1_projection_handles_ties_and_one_coordinate():
    v = torch.tensor([[3.0, -3.0, 3.0, 0.0]])
    assert torch.allclose(project_l1_ball(v, 3.0), torch.tensor([[1.0, -1.0, 1.0, 0.0]]))
    assert torch.allclose(project_l1_ball(torch.tensor([[-5.0]]), 2.0), torch.tensor([[-2.0]]))


def test_linf_and_l2_projections():
    x = torch.tensor([[3.0, -4.0], [0.1, 0.2]])
    assert torch.equal(Linf(0.5, 0.1).project(x), torch.tensor([[0.5, -0.5], [0.1, 0.2]]))
    # ||(3, -4)|| = 5 -> scaled to radius 1; the second row is inside and stays.
    assert torch.allclose(L2(1.0, 0.1).project(x), torch.tensor([[0.6, -0.8], [0.1, 0.2]]))


def test_steps_have_the_step_length():
    torch.manual_seed(3)
    grad = torch.randn(4, 2, 5, 5)
    assert torch.equal(Linf(1.0, 0.2).step(grad), 0.2 * torch.sign(grad))
    assert torch.allclose(per_sample_norm(L2(1.0, 0.3).step(grad), 2), torch.full((4,), 0.3))
    step = L1(1.0, 0.4, sparsity=0.1).step(grad)
    k = math.ceil(0.1 * 50)
    assert ((step != 0).reshape(4, -1).sum(dim=1) == k).all()
    assert torch.allclose(per_sample_norm(step, 1), torch.full((4,), 0.4))
    # The moved coordinates are the largest |grad| ones, in the gradient's sign.
    rows, moved = grad.reshape(4, -1), step.reshape(4, -1)
    for r in range(4):
        top = rows[r].abs().topk(k).indices
        assert torch.equal(torch.sort(moved[r].nonzero().squeeze(1)).values, torch.sort(top).values)
        assert (torch.sign(moved[r, top]) == torch.sign(rows[r, top])).all()


def test_zero_gradient_gives_zero_step():
    zero = torch.zeros(2, 6)
    for norm in (Linf(1.0, 0.1), L2(1.0, 0.1)):
        assert torch.equal(norm.step(zero), zero)


def test_linf_random_init_is_uniform_in_the_cube():
    torch.manual_seed(4)
    delta = Linf(0.3, 0.1).random_init(torch.zeros(64, 3, 4, 4))
    assert float(delta.abs().max()) <= 0.3
    assert abs(float(delta.mean())) < 0.01
    assert abs(float(delta.abs().mean()) - 0.15) < 0.01  # mean of |U(-eps, eps)| is eps / 2


@pytest.mark.parametrize("norm", [L2(0.3, 0.1), L1(0.3, 0.1)])
def test_l2_l1_random_init_has_uniform_radius_in_the_ball(norm):
    torch.manual_seed(4)
    delta = norm.random_init(torch.zeros(512, 3, 4, 4))
    radius = per_sample_norm(delta, norm.p)
    assert (radius <= 0.3 + 1e-6).all()
    assert abs(float(radius.mean()) - 0.15) < 0.02  # uniform radius on [0, eps]
