import math

import pytest
import torch

from ma2t_pl.metrics import build_metrics, model_tasks, task_metrics
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch


@pytest.mark.parametrize(("name", "has_occupancy"), [("uniad_mini", True), ("vad_mini", False)])
def test_model_metrics_run_on_the_model_outputs(name: str, has_occupancy: bool):
    model = build_model(name).eval()
    assert ("occupancy" in model_tasks(model)) is has_occupancy
    metrics = build_metrics(model, prefix="val/")
    batch = make_batch(2)
    with torch.no_grad():
        metrics.update(model(batch).outputs, batch)
    res = metrics.compute()
    assert ("val/occ_iou_near" in res) is has_occupancy
    for key in ("val/det_map", "val/track_amota", "val/map_miou", "val/plan_l2_at_3s"):
        assert math.isfinite(float(res[key])), key
    assert "val/motion_min_ade" in res
    assert all(v.dim() == 0 for v in res.values())


def test_unknown_task_is_refused():
    with pytest.raises(ValueError, match="unknown metric tasks"):
        task_metrics(["detection", "lanes"])
