"""Stop-line violations of hand-made plans against a stop line 10 m ahead across the lane."""

import pytest
import torch

from datamodules import spec
from ma2t_pl.metrics.rules import (
    RuleViolationMetric,
    first_crossing,
    red_light_violations,
    segment_speeds,
    segments_meet,
    stop_sign_violations,
)

LINE = torch.tensor([[-2.0, 10.0], [2.0, 10.0]])  # lidar frame: y forward, so 10 m ahead


def straight(*ys: float) -> torch.Tensor:
    """A plan ``[1, 6, 2]`` straight ahead (x = 0) through the forward positions ``ys``."""

    return torch.stack([torch.zeros(6), torch.tensor(ys)], dim=-1)[None]


STOPS_SHORT = straight(2.0, 4.0, 6.0, 8.0, 9.0, 9.0)  # never reaches y = 10
DRIVES_THROUGH = straight(3.0, 6.0, 9.0, 12.0, 15.0, 18.0)  # 6 m/s, crosses in segment 3
# 8, 8, 2 m/s, then 9 -> 9.1 m in 0.5 s = 0.2 m/s (a stop), then on across the line (segment 4)
STOPS_THEN_GOES = straight(4.0, 8.0, 9.0, 9.1, 11.0, 14.0)


def line(b: int = 1) -> torch.Tensor:
    return LINE.expand(b, 2, 2)


@pytest.mark.parametrize(
    ("plan", "crossing", "red", "stop_sign"),
    [
        (STOPS_SHORT, 6, False, False),
        (DRIVES_THROUGH, 3, True, True),
        (STOPS_THEN_GOES, 4, True, False),
        # slow only after the crossing: the stop came too late
        (straight(3.0, 6.0, 9.0, 12.0, 12.1, 12.1), 3, True, True),
        # the line is crossed in the first segment, before any chance to stop
        (straight(11.0, 11.1, 11.1, 11.1, 11.1, 11.1), 0, True, True),
        # reaching the line counts (the origin is the rear axle), a stop on it comes after
        (straight(5.0, 10.0, 10.0, 10.0, 12.0, 14.0), 1, True, True),
    ],
)
def test_hand_made_plans(plan, crossing, red, stop_sign):
    assert int(first_crossing(plan, line())) == crossing
    assert bool(red_light_violations(plan, line())) is red
    assert bool(stop_sign_violations(plan, line())) is stop_sign


def test_a_plan_beside_the_line_does_not_cross_it():
    beside = torch.tensor([[3.0, 10.0], [6.0, 10.0]])[None]  # the line ends right of x = 3
    assert not bool(red_light_violations(DRIVES_THROUGH, beside))
    turning = torch.tensor([[[0.0, 4.0], [0.0, 8.0], [1.0, 9.5], [4.0, 10.5], [8.0, 11.0],
                             [12.0, 11.0]]])  # fmt: skip
    # segment 3 runs (1, 9.5) -> (4, 10.5) and meets y = 10 at x = 2.5, past the line's end x = 2
    assert int(first_crossing(turning, line())) == 6


def test_segment_speeds_start_at_the_origin():
    torch.testing.assert_close(
        segment_speeds(STOPS_THEN_GOES), torch.tensor([[8.0, 8.0, 2.0, 0.2, 3.8, 6.0]])
    )


def test_segments_meet_handles_touching_collinear_and_degenerate_segments():
    t = torch.tensor
    o, x2 = t([0.0, 0.0]), t([2.0, 0.0])
    assert bool(segments_meet(o, x2, t([1.0, -1.0]), t([1.0, 1.0])))  # proper crossing
    assert bool(segments_meet(o, x2, t([2.0, 0.0]), t([2.0, 1.0])))  # touching at an end
    assert bool(segments_meet(o, x2, t([1.5, 0.0]), t([3.0, 0.0])))  # collinear overlap
    assert not bool(segments_meet(o, x2, t([2.5, 0.0]), t([3.0, 0.0])))  # collinear, apart
    assert bool(segments_meet(t([1.0, 0.0]), t([1.0, 0.0]), o, x2))  # a point on the segment
    assert not bool(segments_meet(t([1.0, 0.5]), t([1.0, 0.5]), o, x2))  # a point off it
    assert not bool(segments_meet(o, x2, t([1.0, 1.0]), t([1.0, 1.0])))  # degenerate line


def test_metric_rates_count_only_the_samples_of_each_rule():
    plans = torch.cat([STOPS_SHORT, DRIVES_THROUGH, STOPS_THEN_GOES] * 2 + [DRIVES_THROUGH])
    red, sign, none = spec.STOP_RULE_RED_LIGHT, spec.STOP_RULE_STOP_SIGN, spec.STOP_RULE_NONE
    rules = torch.tensor([red] * 3 + [sign] * 3 + [none])
    metric = RuleViolationMetric()
    metric.update({"plan_traj": plans[:4]}, {"stop_line": line(4), "stop_rule": rules[:4]})
    metric.update({"plan_traj": plans[4:]}, {"stop_line": line(3), "stop_rule": rules[4:]})
    out = {k: float(v) for k, v in metric.compute().items()}
    # red light: short no, through yes, stop-then-go yes; stop sign: only drive-through
    assert out == pytest.approx(
        {"plan_rule_violation/red_light": 2 / 3, "plan_rule_violation/stop_sign": 1 / 3}
    )


def test_a_rule_without_samples_and_data_without_the_fields_report_nothing():
    metric = RuleViolationMetric()
    metric.update(
        {"plan_traj": DRIVES_THROUGH}, {"stop_line": line(), "stop_rule": torch.tensor([2])}
    )
    metric.update({"plan_traj": DRIVES_THROUGH}, {})  # a real nuScenes batch: skipped
    assert {k: float(v) for k, v in metric.compute().items()} == {
        "plan_rule_violation/stop_sign": 1.0
    }
    empty = RuleViolationMetric()
    empty.update({"plan_traj": DRIVES_THROUGH}, {"stop_rule": torch.tensor([1])})
    assert empty.compute() == {}


def test_unknown_stop_rule_is_named():
    with pytest.raises(ValueError, match=r"stop_rule'\] holds \[3\]"):
        RuleViolationMetric().update(
            {"plan_traj": DRIVES_THROUGH}, {"stop_line": line(), "stop_rule": torch.tensor([3])}
        )
