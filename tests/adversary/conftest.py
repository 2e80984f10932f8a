"""A small test-defined end-to-end model: image -> track -> motion -> plan, four injection points."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from ma2t_pl.injection import EndToEndModel, InjectionPoint, ModelOutput


class ChainModel(EndToEndModel):
    """Conv+BatchNorm perception, two linear stages with dropout; every interface is a point."""

    injection_points = (
        InjectionPoint("img", "camera pixels", feeds="track", kind="image", value_range=(0.0, 1.0)),
        InjectionPoint("track_motion", "track features into motion", feeds="motion"),
        InjectionPoint("track_plan", "track features into planning", feeds="plan"),
        InjectionPoint("motion_plan", "motion features into planning", feeds="plan"),
    )
    module_names = ("track", "motion", "plan")

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU())
        self.track = nn.Linear(4 * 6 * 6, 8)
        self.track_head = nn.Linear(8, 2)
        self.motion = nn.Sequential(nn.Linear(8, 8), nn.Tanh(), nn.Dropout(0.5))
        self.motion_head = nn.Linear(8, 3)
        self.plan = nn.Linear(16, 2)

    def run(self, batch):
        img = self.inject("img", batch["img"])
        track = torch.tanh(self.track(self.backbone(img).flatten(1)))
        motion = self.motion(self.inject("track_motion", track))
        plan_in = torch.cat(
            [self.inject("track_plan", track), self.inject("motion_plan", motion)], dim=1
        )
        plan = self.plan(plan_in)
        losses = {
            "track": F.mse_loss(self.track_head(track), batch["y_track"]),
            "motion": F.mse_loss(self.motion_head(motion), batch["y_motion"]),
            "plan": F.mse_loss(plan, batch["y_plan"]),
        }
        return ModelOutput({"plan": plan}, losses)


class ForeignModel(EndToEndModel):
    """A model that never calls ``inject``: its points come from declare_injection_points."""

    injection_points = (
        InjectionPoint("enc_in", "input of the encoder", feeds="plan"),
        InjectionPoint("head_in", "input of the head", feeds="plan"),
    )
    module_names = ("plan",)

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(5, 6)
        self.head = nn.Linear(6, 2)

    def run(self, batch):
        plan = self.head(torch.relu(self.encoder(batch["x"])))
        return ModelOutput({"plan": plan}, {"plan": F.mse_loss(plan, batch["y"])})


def make_batch(size: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(size, 3, 6, 6, generator=g)
    img[:, :, 0, :] = 0.0  # pixels on both edges of the range exercise the clipping
    img[:, :, -1, :] = 1.0
    return {
        "img": img,
        "y_track": torch.randn(size, 2, generator=g),
        "y_motion": torch.randn(size, 3, generator=g),
        "y_plan": torch.randn(size, 2, generator=g),
    }


@pytest.fixture
def model() -> ChainModel:
    torch.manual_seed(0)
    return ChainModel()


@pytest.fixture
def batch() -> dict[str, torch.Tensor]:
    return make_batch()


@pytest.fixture
def foreign_model() -> ForeignModel:
    torch.manual_seed(0)
    return ForeignModel()


@pytest.fixture
def foreign_batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {"x": torch.randn(4, 5, generator=g), "y": torch.randn(4, 2, generator=g)}
