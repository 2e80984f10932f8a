import math

import pytest
import torch

from ma2t_pl.metrics.detection import DetectionMAP, average_precision
from tests.metrics.builders import make_batch, make_outputs

T = torch.tensor


def test_ap_follows_the_devkit_interpolation():
    # all hits: precision 1 at every recall -> (1 - 0.1) / 0.9
    assert average_precision(T([0.9, 0.8]), T([True, True]), 2) == pytest.approx(1.0)
    assert average_precision(T([0.9]), T([False]), 1) == 0.0
    # FP then TP on 1 box: p(r) = r / 2 on r in [0, 1];
    # sum_{i=21..100} (i / 200 - 0.1) = 24.2 - 8 = 16.2 -> 16.2 / 90 / 0.9 = 0.2
    assert average_precision(T([0.9, 0.8]), T([False, True]), 1) == pytest.approx(0.2)
    # TP, FP, TP on 2 boxes: recall [.5, .5, 1], precision [1, .5, 2/3]; np.interp gives 1 below
    # r = 0.5, 0.5 at r = 0.5, then 0.5 + (r - 0.5) / 3: 39 * 0.9 + 0.4 + (20 + 4.25) = 59.75
    ap = average_precision(T([0.9, 0.8, 0.7]), T([True, False, True]), 2)
    assert ap == pytest.approx(59.75 / 81)


def _two_frames():
    """Frame 0: a car (0, 0) and a pedestrian (10, 0); frame 1: a car at (5, 5)."""

    b0 = make_batch(1, 2, gt_labels=T([[0, 5]]), frame_index=T([0]), timestamp=T([0]))
    b0["gt_boxes"][0, 1, 0] = 10.0
    o0 = make_outputs(1, 2, det_scores=T([[0.9, 0.8]]), det_labels=T([[0, 5]]))
    o0["det_boxes"][0, 0, 0] = 0.7  # 0.7 m off the car: a hit at 1, 2 and 4 m only
    o0["det_boxes"][0, 1, :2] = T([10.0, 0.1])
    b1 = make_batch(1, 1, frame_index=T([1]), timestamp=T([500_000]))
    b1["gt_boxes"][0, 0, :2] = T([5.0, 5.0])
    o1 = make_outputs(1, 1, det_scores=T([[0.2]]))
    o1["det_boxes"][0, 0, :2] = T([5.0, 5.0])
    return [(o0, b0), (o1, b1)]


def test_map_recall_and_absent_classes():
    metric = DetectionMAP()
    for out, batch in _two_frames():
        metric.update(out, batch)
    res = {k: float(v) for k, v in metric.compute().items()}
    # car at 0.5 m: FP (0.9) then TP (0.2) of 2 boxes: p(r) = r up to r = 0.5, 0 beyond:
    # sum_{i=11..50} (i - 10) / 100 = 8.2 -> 8.2 / 81; at 1, 2, 4 m both hit: AP 1
    car = (8.2 / 81 + 3.0) / 4
    assert res["det_ap_car"] == pytest.approx(car)
    assert res["det_ap_pedestrian"] == pytest.approx(1.0)
    assert res["det_map"] == pytest.approx((car + 1.0) / 2)
    # recall at 2 m counts detections with score >= 0.3: the frame-1 car (0.2) is missed
    assert res["det_recall_car"] == pytest.approx(0.5)
    assert res["det_recall_pedestrian"] == pytest.approx(1.0)
    assert math.isnan(res["det_ap_bus"]) and math.isnan(res["det_recall_bus"])


def test_a_repeated_sample_is_counted_once():
    once, twice = DetectionMAP(), DetectionMAP()
    frames = _two_frames()
    for out, batch in frames:
        once.update(out, batch)
    for out, batch in frames + frames[:1]:  # frame 0 again, as a padding sampler would
        twice.update(out, batch)
    assert float(twice.compute()["det_map"]) == pytest.approx(float(once.compute()["det_map"]))


def test_missing_field_is_named():
    out = make_outputs(1, 1)
    del out["det_scores"]
    with pytest.raises(KeyError, match="det_scores"):
        DetectionMAP().update(out, make_batch(1, 1))
