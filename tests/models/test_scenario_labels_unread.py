"""No model reads the scenario labels: ``ability`` is for the metrics only, and ``stop_line``,
``stop_rule`` and ``lead`` are targets of the traffic-rule and lead queries, never inputs. So a
model's outputs are the same whatever the labels say, its losses the same whatever ``ability``
says, and the stop and lead labels move only the plan loss, which holds those heads'."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import ABILITIES, STOP_RULE_RED_LIGHT
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch
from tests.models.model_checks import COARSE_GRID


def _outputs_equal(a, b) -> None:
    for key, value in a.outputs.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, b.outputs[key]), key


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
    relabelled = dict(labelled)
    relabelled["ability"] = torch.tensor([-1, 2])
    restopped = dict(relabelled)
    restopped["stop_line"] = torch.tensor([[[-3.0, 20.0], [3.0, 20.0]], [[0.0, 5.0], [4.0, 5.0]]])
    restopped["stop_rule"] = torch.tensor([0, STOP_RULE_RED_LIGHT])
    releads = dict(relabelled)
    releads["lead"] = torch.tensor([[1.0, 1.0, 30.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    model.eval()
    with torch.no_grad():
        outs = [model(b) for b in (batch, labelled, relabelled, restopped, releads)]
    for other in outs[1:]:
        _outputs_equal(outs[0], other)
    for other in outs[1:3]:  # the ability label: nothing at all
        for key, value in outs[0].losses.items():
            assert torch.equal(value, other.losses[key]), key
    for moved in outs[3:]:  # the stop and lead labels are the heads' targets, in the plan loss
        changed = {k for k, v in outs[0].losses.items() if not torch.equal(v, moved.losses[k])}
        assert changed == {"plan"}
