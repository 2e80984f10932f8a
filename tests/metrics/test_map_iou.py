import math

import pytest
import torch

from ma2t_pl.metrics.map_iou import MapIoU
from tests.metrics.builders import make_batch, make_outputs


def test_iou_sums_over_the_dataset_per_class():
    metric = MapIoU()
    out, batch = make_outputs(1), make_batch(1)
    out["map_seg"][0, 0, 0, 0:2] = 1.0  # drivable: 2 predicted cells ...
    batch["map_masks"][0, 0, 0, 1:3] = 1.0  # ... 2 true cells, 1 shared: I = 1, U = 3
    out["map_seg"][0, 2, 5, 5] = 1.0  # ped_crossing: a false positive, no truth
    metric.update(out, batch)
    out, batch = make_outputs(1), make_batch(1)
    out["map_seg"][0, 0, 9, 9] = 1.0  # drivable: exact single cell, I = 1, U = 1
    batch["map_masks"][0, 0, 9, 9] = 1.0
    metric.update(out, batch)
    res = {k: float(v) for k, v in metric.compute().items()}
    assert res["map_iou_drivable_area"] == pytest.approx(0.5)  # 2 / 4, not the mean (1/3 + 1) / 2
    assert math.isnan(res["map_iou_lane_divider"])  # empty union everywhere
    assert res["map_iou_ped_crossing"] == 0.0
    assert res["map_miou"] == pytest.approx(0.25)  # NaN class left out


def test_grid_mismatch_is_named():
    out = make_outputs(1, map_seg=torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="same BEV grid"):
        MapIoU().update(out, make_batch(1))
