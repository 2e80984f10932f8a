"""Route completion and the off-route share, as Bench2Drive's two criteria measure them."""

from __future__ import annotations

import numpy as np
import pytest

from ma2t_pl.closed_loop.progress import RouteProgress

ROUTE = np.stack([np.arange(0.0, 101.0, 1.0), np.zeros(101)], -1)  # 100 m, points 1 m apart


def test_completion_is_the_last_point_passed():
    p = RouteProgress(ROUTE)
    for x in np.arange(0.0, 30.5, 0.4):  # last x = 30.4
        p.update(np.array([x, 0.0]))
    assert p.completion == pytest.approx(30.0)
    p.update(np.array([10.0, 0.0]))  # backing up loses nothing
    assert p.completion == pytest.approx(30.0)


def test_jumping_ahead_gains_nothing():
    """Points are searched two ahead of the last passed: a car that appears far along does not
    complete the route in between."""
    p = RouteProgress(ROUTE)
    p.update(np.array([0.5, 0.0]))
    p.update(np.array([60.0, 0.0]))
    assert p.completion == pytest.approx(2.0)


def test_goal_sets_100():
    p = RouteProgress(ROUTE)
    for x in np.arange(0.0, 99.9, 0.4):  # up to 99.6 m: 99 % passed, not above 99 %
        p.update(np.array([x, 0.0]))
    assert not p.reached_goal and p.completion == pytest.approx(99.0)
    p.update(np.array([100.2, 0.0]))  # past the last point, within 10 m of it
    assert p.reached_goal and p.completion == 100.0
    p.update(np.array([0.0, 0.0]))
    assert p.completion == 100.0


def test_outside_share():
    """Driven 40 m, the stretch from 20 to 30 m outside the lanes: 25 %."""
    p = RouteProgress(ROUTE)
    for x in np.arange(0.0, 40.3, 0.25):  # last x = 40.25
        p.update(np.array([x, 0.5]), outside_lanes=20.0 < x <= 30.0)
    assert p.driven_m == pytest.approx(40.0)
    assert p.outside_m == pytest.approx(10.0)
    assert p.outside_percent == pytest.approx(25.0)
