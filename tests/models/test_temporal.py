"""Temporal models: the previous keyframes' BEV, aligned by ego motion, without gradients."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import BEVGrid
from ma2t_pl.models.bev import TemporalFusion, align_previous_bev
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch

GRID = BEVGrid(resolution=2.0)  # 32 x 32 cells of 2 m over +-32 m


def translation(dx: float, dy: float, batch: int = 1) -> torch.Tensor:
    t = torch.eye(4).repeat(batch, 1, 1)
    t[:, 0, 3], t[:, 1, 3] = dx, dy
    return t


def with_history(batch: dict, prev_img: torch.Tensor | None = None, frames: int = 2) -> dict:
    b = batch["img"].shape[0]
    batch = dict(batch)
    one = batch["img"].flip(-1) if prev_img is None else prev_img
    batch["prev_img"] = torch.stack([one * (1 - 0.1 * k) for k in range(frames)], 1)
    batch["prev_lidar2img"] = torch.stack([batch["lidar2img"]] * frames, 1)
    # the ego drove 5 m forward (+y) per keyframe
    batch["prev2lidar"] = torch.stack(
        [translation(0.0, -5.0 * (k + 1), b) for k in range(frames)], 1
    )
    batch["prev_valid"] = torch.ones(b, frames, dtype=torch.bool)
    return batch


def test_previous_bev_moves_back_by_the_ego_motion():
    prev = torch.zeros(1, 1, 32, 32)
    prev[0, 0, 20, 7] = 1.0  # something at row 20 of the previous frame
    # the ego moved one cell (2 m) forward: the previous frame's origin is at y = -2 m now, so
    # a point of the previous frame lies one row further back (lower y) in this frame
    aligned = align_previous_bev(prev, translation(0.0, -2.0), GRID)
    expected = torch.zeros_like(prev)
    expected[0, 0, 19, 7] = 1.0
    assert torch.allclose(aligned, expected, atol=1e-5)
    # a sideways move of one cell shifts the columns the same way; no move changes nothing
    sideways = align_previous_bev(prev, translation(2.0, 0.0), GRID)
    assert sideways[0, 0, 20, 8] == pytest.approx(1.0, abs=1e-5)
    assert torch.allclose(align_previous_bev(prev, translation(0.0, 0.0), GRID), prev, atol=1e-6)


def test_fusion_starts_as_the_single_frame_model_and_ignores_an_invalid_history():
    torch.manual_seed(0)
    fusion = TemporalFusion(GRID, 8, frames=2)
    bev, prev = torch.randn(2, 8, 16, 16), torch.randn(2, 2, 8, 16, 16)
    moved = torch.stack([translation(0.0, -3.0, 2), translation(0.0, -6.0, 2)], 1)
    assert torch.equal(fusion(bev, prev, moved, torch.ones(2, 2, dtype=torch.bool)), bev)
    torch.nn.init.normal_(fusion.fuse[-1].weight)  # as after some training
    valid = torch.tensor([[False, False], [True, False]])
    other = prev.clone()
    other[:, 1] = torch.randn_like(other[:, 1])  # only the invalid second frame differs
    assert torch.equal(fusion(bev, prev, moved, valid), fusion(bev, other, moved, valid))
    other[1, 0] = torch.randn_like(other[1, 0])  # a valid frame counts
    a, b = fusion(bev, prev, moved, valid), fusion(bev, other, moved, valid)
    assert torch.equal(a[0], b[0]) and not torch.allclose(a[1], b[1])
    with pytest.raises(ValueError, match="expects 2 previous frames"):
        fusion(bev, prev[:, :1], moved[:, :1], valid[:, :1])


@pytest.mark.parametrize("name", ["uniad_mini", "vad_mini"])
def test_temporal_model_sees_the_history_but_sends_no_gradient_into_it(name: str):
    torch.manual_seed(0)
    model = build_model(name, grid=GRID, dim=16, num_queries=8, bev_size=(16, 16), history=2)
    torch.nn.init.normal_(model.temporal_fusion.fuse[-1].weight, std=0.5)
    batch = with_history(make_batch(2, grid=GRID))
    batch["prev_img"] = batch["prev_img"].clone().requires_grad_(True)
    result = model(batch)
    sum(result.losses.values()).backward()
    assert batch["prev_img"].grad is None  # BEVFormer's history BEV: no gradients
    assert model.temporal_fusion.fuse[0].weight.grad is not None
    other = model(with_history(make_batch(2, grid=GRID), prev_img=torch.zeros_like(batch["img"])))
    assert not torch.allclose(result.outputs["plan_traj"], other.outputs["plan_traj"])


def test_history_bev_is_computed_once_per_batch_and_weights():
    torch.manual_seed(0)
    model = build_model(
        "uniad_mini", grid=GRID, dim=16, num_queries=8, bev_size=(16, 16), history=2
    )
    calls = []
    model.bev.register_forward_hook(lambda *_: calls.append(1))
    batch = with_history(make_batch(2, grid=GRID))
    first = model(batch).outputs["plan_traj"]
    assert len(calls) == 2  # this frame's BEV and the two history frames in one call
    again = model(batch).outputs["plan_traj"]  # e.g. the next PGD step: the history is reused
    assert len(calls) == 3 and torch.equal(first, again)
    model(with_history(make_batch(2, grid=GRID)))  # a new batch: recomputed
    assert len(calls) == 5
    batch2 = with_history(make_batch(2, grid=GRID))
    model(batch2)
    assert len(calls) == 7
    sum(model(batch2).losses.values()).backward()
    torch.optim.SGD(model.parameters(), lr=0.1).step()  # new weights: recomputed
    model(batch2)
    assert len(calls) == 10
    with torch.no_grad():
        batch2["prev_img"].mul_(0.5)  # the same tensor changed in place: recomputed
    model(batch2)
    assert len(calls) == 12


@pytest.mark.parametrize("name", ["uniad_mini", "vad_mini"])
def test_temporal_model_without_history_names_the_data_option(name: str):
    model = build_model(name, grid=GRID, dim=16, num_queries=8, bev_size=(16, 16), history=2)
    with pytest.raises(KeyError, match="data.history: 2"):
        model(make_batch(1, grid=GRID))
    with pytest.raises(ValueError, match="data.history: 2"):
        model(with_history(make_batch(1, grid=GRID), frames=1))


@pytest.mark.parametrize("name", ["uniad_mini", "vad_mini"])
def test_single_frame_models_keep_their_parameters(name: str):
    # checkpoints of single-frame models stay loadable: history=0 adds nothing
    keys = build_model(name, grid=GRID, dim=16, num_queries=8, bev_size=(16, 16)).state_dict()
    assert not [k for k in keys if "temporal" in k]
