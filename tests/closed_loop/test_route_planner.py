"""Bench2Drive's target point and sparse route."""

from __future__ import annotations

import numpy as np

from ma2t_pl.closed_loop.route_planner import TargetPointPlanner, downsample_route


def test_downsample_every_50_m_and_where_asked():
    dense = np.stack([np.arange(0.0, 201.0), np.zeros(201)], -1)
    keep = np.zeros(201, dtype=bool)
    keep[120] = True
    ids = downsample_route(dense, keep=keep)
    assert ids[0] == 0 and ids[-1] == 200 and 120 in ids
    assert np.all(np.diff(dense[ids, 0]) <= 52.0)


def test_target_is_the_node_after_the_reached_one():
    nodes = np.array([[0.0, 0.0], [10.0, 0.0], [60.0, 0.0], [110.0, 0.0]])
    planner = TargetPointPlanner(nodes)
    np.testing.assert_allclose(planner.step(np.array([1.0, 0.0])), [10.0, 0.0])
    np.testing.assert_allclose(planner.step(np.array([7.0, 0.0])), [60.0, 0.0])  # 10 m within 4
    np.testing.assert_allclose(planner.step(np.array([12.0, 0.0])), [60.0, 0.0])
    for x in (58.0, 108.0, 130.0):  # the route keeps two nodes; the last stays the target
        target = planner.step(np.array([x, 0.0]))
    np.testing.assert_allclose(target, [110.0, 0.0])
