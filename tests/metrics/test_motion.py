import math

import pytest
import torch

from ma2t_pl.metrics.motion import MotionMetric, min_displacement_errors
from tests.metrics.builders import make_batch, make_outputs


def _scene():
    batch = make_batch(1, 3)
    steps = torch.arange(1.0, 13.0)
    batch["gt_labels"][0] = torch.tensor([0, 5, 0])  # car, pedestrian, car
    batch["gt_boxes"][0, :, 0] = torch.tensor([0.0, 10.0, -10.0])
    fut = batch["agent_fut_traj"][0]
    fut[0, :, 1] = steps  # car 0 drives along +y at 2 m/s ...
    batch["gt_boxes"][0, 0, 7:9] = torch.tensor([0.0, 1.0])  # ... but its velocity says 1 m/s
    fut[1, :, 0] = 10.0  # pedestrian stands at (10, 0) ...
    batch["agent_fut_mask"][0, 1, 4:] = 0.0  # ... annotated for 4 steps only
    fut[2, :, 0] = -10.0

    out = make_outputs(1, 4)
    out["det_boxes"][0, :, 0] = torch.tensor([0.5, 10.0, 0.2, -10.0])
    out["det_boxes"][0, 1, 1] = 0.3
    out["det_scores"][0] = torch.tensor([0.9, 0.8, 0.5, 0.1])
    out["det_labels"][0] = torch.tensor([0, 5, 0, 0])
    trajs = out["motion_trajs"][0]
    trajs[0] = fut[0] + torch.tensor([50.0, 0.0])  # far modes
    trajs[0, 0] = fut[0] + torch.tensor([1.0, 0.0])  # ADE 1, FDE 1
    trajs[0, 1] = fut[0]
    trajs[0, 1, -1, 0] += 3.0  # ADE 3 / 12, FDE 3
    trajs[1] = fut[1] + torch.tensor([0.0, 3.0])  # 3 m off at every step ...
    trajs[1, :, 4:] = 1000.0  # ... and garbage where the pedestrian is not annotated
    return out, batch


def test_matched_agents_only_with_masked_steps():
    out, batch = _scene()
    metric = MotionMetric()
    metric.update(out, batch)
    res = {k: float(v) for k, v in metric.compute().items()}
    # det 0 -> car 0: minADE 0.25 (mode 1), minFDE 1 (mode 0), no miss
    # det 1 -> pedestrian: ADE 3 and FDE 3 at its last valid step 3, a miss (> 2 m)
    # det 2 (closer to car 0 but lower score) finds car 0 taken; det 3 is under the 0.3 threshold
    assert res["motion_matched"] == 2
    assert res["motion_min_ade"] == pytest.approx((0.25 + 3.0) / 2)
    assert res["motion_min_fde"] == pytest.approx((1.0 + 3.0) / 2)
    assert res["motion_miss_rate"] == pytest.approx(0.5)
    # constant velocity on the same two agents: the car falls 0.5 m behind per step (ADE 3.25,
    # FDE 6); the standing pedestrian (velocity 0) is exact
    assert res["motion_cv_min_ade"] == pytest.approx((3.25 + 0.0) / 2)
    assert res["motion_cv_min_fde"] == pytest.approx((6.0 + 0.0) / 2)
    # from the detected centres instead: det 0 starts 0.5 m right of the car, so step k (t = k/2
    # s, 1 m/s against the true 2 m/s) is sqrt(0.5^2 + (k/2)^2) off; det 1 stays 0.3 m off
    car = [math.hypot(0.5, k / 2) for k in range(1, 13)]
    assert res["motion_cv_det_min_ade"] == pytest.approx((sum(car) / 12 + 0.3) / 2)
    assert res["motion_cv_det_min_fde"] == pytest.approx((car[-1] + 0.3) / 2)


def test_score_threshold_is_configurable():
    out, batch = _scene()
    metric = MotionMetric(score_threshold=0.05)
    metric.update(out, batch)
    res = metric.compute()
    # det 3 now matches car 2, which stays at (-10, 0) while det 3's modes sit at the origin: 10 m
    assert float(res["motion_matched"]) == 3
    assert float(res["motion_min_fde"]) == pytest.approx((1.0 + 3.0 + 10.0) / 3)


def test_functional_twin_uses_the_last_valid_step():
    pred = torch.zeros(1, 2, 3, 2)
    pred[0, 1, :, 0] = torch.tensor([1.0, 2.0, 9.0])
    gt = torch.zeros(1, 3, 2)
    mask = torch.tensor([[1.0, 1.0, 0.0]])
    ade, fde = min_displacement_errors(pred, gt, mask)
    assert ade.tolist() == [0.0] and fde.tolist() == [0.0]  # mode 0 is exact
    ade, fde = min_displacement_errors(pred[:, 1:], gt, mask)
    assert ade.tolist() == [1.5] and fde.tolist() == [2.0]  # step 2 (9 m) is not annotated
