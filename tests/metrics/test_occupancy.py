import pytest
import torch

from datamodules import spec
from ma2t_pl.metrics.occupancy import OccupancyIoU, near_window


def test_near_window_is_the_30_m_square_around_the_ego_of_the_default_grid():
    window = near_window(spec.DEFAULT_BEV_GRID, 30.0)
    assert int(window.sum()) == 900  # 30 x 30 cells of 1 m
    rows, cols = window.nonzero().unbind(1)
    # the grid starts 16 m behind: row 1's centre is y = -16 + 1.5 = -14.5, row 30's y = 14.5;
    # column 17's centre is x = -32 + 17.5 = -14.5
    assert (int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())) == (1, 30, 17, 46)


def test_near_and_far_iou_over_all_frames():
    hb, wb = spec.DEFAULT_BEV_GRID.shape
    logits = torch.full((1, spec.OCC_FRAMES, hb, wb), -1.0)
    target = torch.zeros(1, spec.OCC_FRAMES, hb, wb)
    logits[0, 0, 16, 32] = target[0, 0, 16, 32] = 1.0  # TP next to the ego
    logits[0, 1, 0, 0] = 1.0  # FP in the far corner, outside the near window
    target[0, 4, 20, 40] = 1.0  # FN at (x, y) = (8.5, 4.5), inside the near window
    metric = OccupancyIoU()
    metric.update({"occ_logits": logits}, {"occ_future": target})
    res = metric.compute()
    assert float(res["occ_iou_near"]) == pytest.approx(0.5)  # 1 / (1 + 0 + 1)
    assert float(res["occ_iou_far"]) == pytest.approx(1 / 3)  # 1 / (1 + 1 + 1)


def test_occupancy_on_another_grid_is_refused_by_name():
    with pytest.raises(ValueError, match="occ_logits"):
        OccupancyIoU().update(
            {"occ_logits": torch.zeros(1, 5, 32, 32)}, {"occ_future": torch.zeros(1, 5, 32, 32)}
        )
    with pytest.raises(ValueError, match="window"):
        OccupancyIoU(spec.BEVGrid(20.0, 30.0, 20.0, 30.0), near_size_m=30.0)
