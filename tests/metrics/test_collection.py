import math

import pytest
import torch

from ma2t_pl.metrics import build_metrics, model_tasks, task_metrics
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch
from tests.metrics.builders import make_batch as metric_batch
from tests.metrics.builders import make_outputs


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


def test_planning_holds_the_scenario_metrics_which_skip_data_without_their_fields():
    batch = metric_batch(2)
    metrics = task_metrics(["planning"], prefix="val/")
    metrics.update(make_outputs(2), batch)
    assert not any("/" in k.removeprefix("val/") for k in metrics.compute())  # real nuScenes
    batch.update(
        ability=torch.tensor([4, -1]),
        stop_rule=torch.tensor([1, 0]),
        stop_line=torch.tensor([[[-2.0, 0.5], [2.0, 0.5]]]).expand(2, 2, 2),
    )
    metrics = task_metrics(["planning"], prefix="val/")
    metrics.update(make_outputs(2), batch)
    res = {k: float(v) for k, v in metrics.compute().items()}
    assert res["val/plan_l2_at_avg/traffic_signs"] == 0.0 and "val/plan_col_at_avg/free" in res
    assert res["val/plan_rule_violation/red_light"] == 0.0  # a standing plan stops short
    assert "val/plan_rule_violation/stop_sign" not in res
