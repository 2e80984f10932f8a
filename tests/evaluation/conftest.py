"""A tiny analytic end-to-end model for the evaluation attacks: linear planner, quadratic aux."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from ma2t_pl.evaluation.objectives import Damage
from ma2t_pl.injection import EndToEndModel, InjectionPoint, ModelOutput

SHAPE = (6, 3, 4, 6)


class AnalyticModel(EndToEndModel):
    """``plan_traj = A x`` (6 waypoints), plan loss = masked L2, aux = (v . x)^2 / d."""

    injection_points = (
        InjectionPoint("img", "camera pixels", feeds="plan", kind="image", value_range=(0.0, 1.0)),
        InjectionPoint("feat", "pooled features into planning", feeds="plan"),
    )
    module_names = ("aux", "plan")

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(3)
        d = 6 * 3 * 4 * 6
        self.register_buffer("a", torch.randn(12, d, generator=g) / d**0.5)
        self.register_buffer("v", torch.randn(d, generator=g))

    def run(self, batch):
        x = self.inject("img", batch["img"]).flatten(1)
        feat = self.inject("feat", x @ self.a.T)
        plan = feat.view(-1, 6, 2)
        mask = batch["ego_fut_mask"]
        err = torch.linalg.vector_norm(plan - batch["ego_fut_traj"], dim=-1)
        losses = {
            "aux": ((x @ self.v) ** 2).mean() / x.shape[1],
            "plan": (err * mask).sum() / mask.sum(),
        }
        return ModelOutput({"plan_traj": plan}, losses)


@pytest.fixture
def analytic_model() -> AnalyticModel:
    return AnalyticModel()


@pytest.fixture
def analytic_batch() -> dict:
    g = torch.Generator().manual_seed(5)
    b = 3
    return {
        "img": 0.2 + 0.6 * torch.rand(b, *SHAPE, generator=g),
        "ego_fut_traj": torch.randn(b, 6, 2, generator=g),
        "ego_fut_mask": torch.ones(b, 6),
        "frame_index": torch.arange(b),
        "sample_token": [f"s{i}" for i in range(b)],
    }


class Recorder:
    """An Evaluate over a hand-written per-sample objective that records every point it sees."""

    def __init__(self, objective) -> None:
        self.objective = objective
        self.points: list[Tensor] = []
        self.values: list[Tensor] = []

    def __call__(self, noise, need_grad: bool) -> Damage:
        delta = noise["img"]
        value = self.objective(delta)
        self.points.append(delta.detach().clone())
        self.values.append(value.detach().clone())
        return Damage(value, torch.zeros(delta.shape[0]))
