"""Bench2Drive's collision counting: one crash is one infraction, standing still is no fault."""

from __future__ import annotations

import numpy as np

from ma2t_pl.closed_loop.collisions import CollisionFilter
from ma2t_pl.closed_loop.scoring import InfractionKind


def test_a_long_contact_counts_once():
    f = CollisionFilter()
    events = []
    for k in range(20):  # 1 s of contact while crawling 2 m
        events += f.step(k * 0.05, np.array([0.1 * k, 0.0]), 2.0, [("car_1", "vehicle")])
    assert len(events) == 1 and events[0].kind == InfractionKind.COLLISION_VEHICLE


def test_same_actor_again_after_5_s_and_5_m():
    f = CollisionFilter()
    assert f.step(0.0, np.array([0.0, 0.0]), 3.0, [("car_1", "vehicle")])
    assert not f.step(4.0, np.array([20.0, 0.0]), 3.0, [("car_1", "vehicle")])  # same id, < 5 s
    assert f.step(5.5, np.array([21.0, 0.0]), 3.0, [("car_1", "vehicle")])


def test_another_actor_nearby_is_not_new_until_the_ego_moves_away():
    f = CollisionFilter()
    assert f.step(0.0, np.array([0.0, 0.0]), 3.0, [("car_1", "vehicle")])
    assert not f.step(0.5, np.array([2.0, 0.0]), 3.0, [("walker_2", "pedestrian")])
    hit = f.step(1.0, np.array([6.0, 0.0]), 3.0, [("walker_2", "pedestrian")])
    assert [e.kind for e in hit] == [InfractionKind.COLLISION_PEDESTRIAN]


def test_standing_still_is_not_the_egos_fault():
    f = CollisionFilter()
    assert not f.step(0.0, np.array([0.0, 0.0]), 0.05, [("car_1", "vehicle")])
    assert f.step(0.1, np.array([0.0, 0.0]), 1.0, [("barrier", "static")])[0].kind == (
        InfractionKind.COLLISION_LAYOUT
    )
