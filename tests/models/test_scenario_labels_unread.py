"""No model reads the scenario labels: ``ability``, ``stop_line`` and ``stop_rule`` are for the
metrics only, so a model's outputs and losses are the same whatever they say."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import ABILITIES, STOP_RULE_RED_LIGHT
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch
from tests.models.model_checks import COARSE_GRID


@pytest.mark.parametrize("name", ["uniad_mini", "vad_mini"])
@pytest.mark.parametrize("ego_status", ["planner", "bev"])
def test_outputs_do_not_change_when_the_labels_do(name: str, ego_status: str) -> None:
    torch.manual_seed(0)
    size = (COARSE_GRID.height // 2, COARSE_GRID.width // 2)
    model = build_model(
        name, grid=COARSE_GRID, dim=32, num_queries=16, bev_size=size, ego_status=ego_status
    )
    batch = make_batch(batch_size=2, grid=COARSE_GRID, seed=3)
    labelled = dict(batch)
    labelled["ability"] = torch.tensor([0, len(ABILITIES) - 1])
    labelled["stop_line"] = torch.tensor([[[-3.0, 12.0], [3.0, 12.0]], [[0.0, 5.0], [4.0, 5.0]]])
    labelled["stop_rule"] = torch.tensor([STOP_RULE_RED_LIGHT, 0])
    relabelled = dict(labelled)
    relabelled["ability"] = torch.tensor([-1, 2])
    relabelled["stop_line"] = torch.zeros(2, 2, 2)
    relabelled["stop_rule"] = torch.tensor([0, 2])
    model.eval()
    with torch.no_grad():
        outs = [model(b) for b in (batch, labelled, relabelled)]
    for other in outs[1:]:
        for key, value in outs[0].outputs.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, other.outputs[key]), key
        for key, value in outs[0].losses.items():
            assert torch.equal(value, other.losses[key]), key
