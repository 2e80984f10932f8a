import math

import pytest
import torch

from ma2t_pl.metrics.tracking import GreedyTracker, TrackingAMOTA, mot_counts, track_frames
from tests.metrics.builders import make_batch, make_outputs

T = torch.tensor


def _frame(k: int, gt_xy, dets, ego_next=(0.0, 0.0), instance=(7,)):
    """Frame ``k`` of scene 0 (0.5 s apart); dets = [(x, y, vx, vy, score)], all cars."""

    batch = make_batch(
        1,
        len(gt_xy),
        frame_index=T([k]),
        timestamp=T([500_000 * k]),
        gt_instance=T([list(instance)]),
    )
    batch["gt_boxes"][0, :, :2] = T(gt_xy)
    batch["ego_fut_traj"][0, 0] = T(ego_next)
    out = make_outputs(1, len(dets))
    d = T(dets)
    out["det_boxes"][0, :, 0:2], out["det_boxes"][0, :, 7:9] = d[:, 0:2], d[:, 2:4]
    out["det_scores"][0] = d[:, 4]
    return out, batch


def _switch_and_false_positive():
    # One car (instance 7) stands at the origin for 3 frames. Frame 0's detection claims
    # 10 m/s, so in frame 1 the track is expected 5 m away and a new id starts: an identity switch.
    # Frame 2 adds a confident detection 20 m away from anything: a false positive.
    # (score-0 rows are junk below the tracker's 0.1 input threshold)
    return [
        _frame(0, [[0.0, 0.0]], [[0, 0, 10, 0, 0.9], [30, 30, 0, 0, 0.0]]),
        _frame(1, [[0.0, 0.0]], [[0, 0, 0, 0, 0.9], [30, 30, 0, 0, 0.0]]),
        _frame(2, [[0.0, 0.0]], [[0, 0, 0, 0, 0.9], [20, 0, 0, 0, 0.95]]),
    ]


def test_id_switch_and_false_positive_give_the_hand_computed_amota():
    metric = TrackingAMOTA()
    for out, batch in _switch_and_false_positive():
        metric.update(out, batch)
    tracked = track_frames(metric.frames())
    assert [f.track_id.tolist() for f in tracked] == [[0], [1], [1, 2]]
    counts = mot_counts(tracked, 0, None)
    assert (counts.matches, counts.false_positives, counts.misses, counts.switches) == (3, 1, 0, 1)
    res = metric.compute()
    # TP scores [.9, .9, .9] of P = 3 boxes: every recall level maps to threshold 0.9, which keeps
    # the 0.95 false positive; recall 1 -> MOTAR = 1 - (IDS 1 + FP 1 + FN 0 - 0) / 3 = 1/3
    assert float(res["track_amota"]) == pytest.approx(1 / 3)
    assert float(res["track_amotp"]) == pytest.approx(0.0)


def test_unreached_recall_levels_count_zero_and_low_score_tracks_drop_out():
    # 4 cars in one frame; two found (scores 0.9 and 0.5), one false positive at 0.3.
    gt = [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]]
    dets = [[0, 0, 0, 0, 0.9], [10, 0, 0, 0, 0.5], [-20, 0, 0, 0, 0.3]]
    metric = TrackingAMOTA()
    metric.update(*_frame(0, gt, dets, instance=(0, 1, 2, 3)))
    # TP scores [.9, .5]: recall .25 and .5. Levels 0.1 + 0.9 k / 39 reach 0.5 for k = 0..17;
    # their thresholds (>= 0.512) keep only the 0.9 track: recall 0.25, errors 3 FN - 0.75 * 4 = 0
    # -> MOTAR 1; the 22 unreached levels give 0: AMOTA = 18 / 40
    assert float(metric.compute()["track_amota"]) == pytest.approx(18 / 40)


def test_ego_motion_is_compensated_on_a_turn():
    # The ego drives a left arc of radius 20 m, turning phi = 0.2 rad per frame; a car stands
    # still at world (3, 15) (world = the first lidar frame). Its lidar-frame position changes
    # every frame, but in the scene frame it must stay put and keep one id.
    radius, phi = 20.0, 0.2
    chord = (-radius * (1 - math.cos(phi)), radius * math.sin(phi))  # in the previous frame
    world = torch.tensor([3.0, 15.0])
    theta, shift = 0.0, torch.zeros(2)
    metric = TrackingAMOTA()
    for k in range(4):
        rot = torch.tensor(
            [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
        )
        local = rot.T @ (world - shift)
        x, y = local.tolist()
        metric.update(*_frame(k, [[x, y]], [[x, y, 0, 0, 0.9]], ego_next=chord))
        shift = shift + rot @ torch.tensor(chord)
        theta += phi
    tracked = track_frames(metric.frames())
    for f in tracked:
        torch.testing.assert_close(f.xy[0], world, atol=1e-4, rtol=0)
        torch.testing.assert_close(f.gt_xy[0], world, atol=1e-4, rtol=0)
    assert [f.track_id.tolist() for f in tracked] == [[0]] * 4
    assert float(metric.compute()["track_amota"]) == pytest.approx(1.0)


def test_tracks_age_out_after_max_age_missed_frames():
    one = (T([[0.0, 0.0]]), T([[0.0, 0.0]]), T([0.9]), T([0]))
    none = (torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0), torch.zeros(0, dtype=torch.long))
    for max_age, expected in ((1, 1), (3, 0)):
        tracker = GreedyTracker(max_age=max_age)
        tracker.step(*one, dt=0.5)
        tracker.step(*none, dt=0.5)
        tracker.step(*none, dt=0.5)  # unseen for 2 frames
        assert tracker.step(*one, dt=0.5).tolist() == [expected]


def test_repeated_frames_do_not_add_switches():
    frames = _switch_and_false_positive()
    metric = TrackingAMOTA()
    for out, batch in frames + frames[1:2]:
        metric.update(out, batch)
    assert float(metric.compute()["track_amota"]) == pytest.approx(1 / 3)
