"""``dense_velocity`` / ``dense_offset``: each map is trained at the agents' centres and feeds
boxes and Motion."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.models.heatmap import dense_offset_loss, dense_velocity_loss
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch
from tests.models.model_checks import COARSE_GRID

HEADS = [
    ("dense_velocity", "velocity_head", dense_velocity_loss),
    ("dense_offset", "offset_head", dense_offset_loss),
]


@pytest.mark.parametrize(("flag", "head", "dense_loss"), HEADS)
@pytest.mark.parametrize(("name", "detection"), [("uniad_mini", "track"), ("vad_mini", "det")])
def test_a_dense_head_adds_its_loss_and_is_trained_by_it(
    name: str, detection: str, flag: str, head: str, dense_loss
) -> None:
    size = (COARSE_GRID.height // 2, COARSE_GRID.width // 2)
    kwargs = dict(grid=COARSE_GRID, dim=32, num_queries=16, bev_size=size)
    torch.manual_seed(0)
    plain = build_model(name, **kwargs)
    torch.manual_seed(0)
    dense = build_model(name, **{flag: True}, **kwargs)
    missing, unexpected = dense.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(key.startswith(f"{head}.") for key in missing)
    batch = make_batch(2, grid=COARSE_GRID)

    # zero-initialised map: the same outputs, plus the dense loss of an all-zero map
    with torch.no_grad():
        base, out = plain(batch), dense(batch)
    torch.testing.assert_close(out.outputs["motion_trajs"], base.outputs["motion_trajs"])
    zero_map = torch.zeros(2, 2, *size)
    expected = dense_loss(zero_map, batch["gt_boxes"], batch["agent_mask"], COARSE_GRID)
    assert expected > 0
    torch.testing.assert_close(out.losses[detection] - base.losses[detection], expected)

    out = dense(batch)
    grads = torch.autograd.grad(out.losses[detection], list(getattr(dense, head).parameters()))
    assert all(torch.isfinite(g).all() for g in grads) and grads[-1].abs().sum() > 0
