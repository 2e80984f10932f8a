"""Arcline paths (the map expansion's lane centrelines) against hand-worked poses and the devkit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datamodules.synthetic import arclines, roads


def test_a_left_quarter_circle_ends_a_radius_ahead_and_a_radius_left():
    a = arclines.make_arcline((1.0, 2.0, 0.0), "LSL", 10.0, [10.0 * math.pi / 2, 0.0, 0.0])
    np.testing.assert_allclose(a["end_pose"], [11.0, 12.0, math.pi / 2], atol=1e-12)
    # halfway: 45 degrees round the centre (1, 12)
    x, y, yaw = arclines.pose_at(a, 10.0 * math.pi / 4)
    assert (x, y) == pytest.approx(
        (1.0 + 10.0 * math.sin(math.pi / 4), 12.0 - 10.0 * math.cos(math.pi / 4))
    )
    assert yaw == pytest.approx(math.pi / 4)


def test_straight_then_right_arc_then_straight():
    a = arclines.make_arcline((0.0, 0.0, math.pi / 2), "RSR", 5.0, [0.0, 3.0, 5.0 * math.pi])
    # 3 m north, then a right half circle of radius 5: 10 m east, heading south
    np.testing.assert_allclose(a["end_pose"], [10.0, 3.0, -math.pi / 2], atol=1e-12)


def test_a_reversed_lane_is_the_same_curve_driven_backwards():
    lane = [
        arclines.straight((0.0, 0.0, 0.0), 4.0),
        arclines.make_arcline((4.0, 0.0, 0.0), "LSL", 8.0, [8.0 * math.pi / 2, 2.0, 0.0]),
    ]
    back = arclines.reverse(lane)
    assert [a["shape"] for a in back] == ["RSR", "RSR"]
    np.testing.assert_allclose(back[0]["start_pose"], [12.0, 10.0, -math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(back[-1]["end_pose"], [0.0, 0.0, -math.pi], atol=1e-12)
    fwd = arclines.discretize_lane(lane, 0.25)[:, :2]
    bwd = arclines.discretize_lane(back, 0.25)[:, :2]
    gaps = np.linalg.norm(bwd[:, None] - fwd[None], axis=-1).min(axis=1)
    assert gaps.max() < 0.13  # every backward point on the forward curve, within half a step

    def length(arcs):
        return sum(sum(a["segment_length"]) for a in arcs)

    assert length(back) == pytest.approx(length(lane))


@pytest.mark.parametrize("shape", ["SLS", "LS", "XSL"])
def test_shapes_the_format_cannot_hold_are_refused(shape):
    with pytest.raises(ValueError, match="arcline shape"):
        arclines.make_arcline((0.0, 0.0, 0.0), shape, 5.0, [1.0, 1.0, 1.0])


def test_poses_equal_the_devkits_walk_of_the_same_records():
    apu = pytest.importorskip("nuscenes.map_expansion.arcline_path_utils")
    for a in (
        arclines.make_arcline((3.0, -2.0, 0.3), "LSL", 12.0, [4.0, 5.0, 6.0]),
        arclines.make_arcline((0.0, 1.0, -2.0), "RSR", 7.0, [0.0, 2.0, 9.0]),
        arclines.straight((5.0, 5.0, 1.0), 11.0),
    ):
        for d in np.linspace(1e-6, sum(a["segment_length"]), 23):  # the devkit asserts d > 0
            theirs = apu.pose_at_length(a, float(d))
            ours = arclines.pose_at(a, float(d))
            np.testing.assert_allclose(ours[:2], theirs[:2], atol=1e-9)
            assert math.cos(ours[2] - theirs[2]) == pytest.approx(1.0)


def test_layout_lanes_trace_the_paths_the_agents_drive():
    for seed in range(6):
        rng = np.random.default_rng(seed)
        lay = roads.build_layout(rng, 1 + seed % 2, 250.0)
        n = len(lay.pieces)
        first = len(lay.map.lanes) - 2 * lay.lanes * n  # the crossroads' lanes come first
        for k, path in enumerate(lay.forward_lanes + lay.backward_lanes):
            chain = lay.map.lanes[first + k * n : first + (k + 1) * n]
            assert [lane.connector for lane in chain] == [
                p.kind == "junction" for p in (lay.pieces if k < lay.lanes else lay.pieces[::-1])
            ]
            for a, b in zip(chain, chain[1:], strict=False):
                assert a.outgoing == [lay.map.lanes.index(b)]
                np.testing.assert_allclose(
                    a.arclines[-1]["end_pose"][:2], b.arclines[0]["start_pose"][:2], atol=1e-9
                )
            poses = np.concatenate([arclines.discretize_lane(lane.arclines, 0.1) for lane in chain])
            inside = path.points[path.piece >= 0]
            gap = np.linalg.norm(inside[:, None] - poses[None, :, :2], axis=-1).min(axis=1)
            assert gap.max() < 0.06, (seed, k)
