"""Manoeuvres across another stream: the pull-out path, the gate's gap acceptance, and the
expert of the overtaking, merging and give-way scenarios, which waits for a gap, then goes, and
never touches anyone."""

from __future__ import annotations

import numpy as np
import pytest

from datamodules.synthetic.agents import STATIC, VEHICLE, Actor, Simulation
from datamodules.synthetic.collisions import box_corners, expert_collisions, overlaps
from datamodules.synthetic.maneuver_scenarios import CATALOGUE as MANOEUVRES
from datamodules.synthetic.maneuvers import (
    SHIFT_LENGTH,
    Conflict,
    Gate,
    gate_for,
    lateral_offset,
    shifted_path,
    time_to_cover,
)
from datamodules.synthetic.roads import PATH_EXTENSION, PATH_STEP, resample
from datamodules.synthetic.world import SIM_HZ, build_scene

ROAD = 400.0  # m of straight test road
EGO_START = PATH_EXTENSION + 20.0
OBSTACLE_AT = PATH_EXTENSION + 90.0  # arc length of the stopped car's centre


def _straight(y: float, backwards: bool = False):
    x = np.linspace(0.0, ROAD, int(ROAD / 0.25) + 1)
    pts = np.stack([x, np.full_like(x, y)], axis=1)
    return resample(pts[::-1] if backwards else pts)


def _car(name: str, kind: int, **kwargs: object) -> Actor:
    return Actor(name, "vehicle.car", (1.9, 4.6, 1.7), kind, **kwargs)  # type: ignore[arg-type]


def test_a_shifted_path_keeps_the_base_before_the_shift_and_runs_abreast_of_the_target() -> None:
    base, target = _straight(0.0), _straight(3.5, backwards=True)
    s_out, s_back = PATH_EXTENSION + 50.0, PATH_EXTENSION + 80.0
    path = shifted_path(base, target, s_out, s_back)
    k_out = int(s_out / PATH_STEP)
    np.testing.assert_array_equal(path.points[:k_out], base.points[:k_out])  # arc lengths kept
    beside = np.arange(s_out + SHIFT_LENGTH + 1.0, s_back, 1.0)  # the shift is a bit longer
    np.testing.assert_allclose(path.pose(beside)[0][:, 1], 3.5, atol=1e-6)
    after = np.arange(s_back + SHIFT_LENGTH + 1.0, s_back + 60.0, 1.0)
    np.testing.assert_allclose(path.pose(after)[0][:, 1], 0.0, atol=1e-6)
    assert np.allclose(np.diff(path.points, axis=0).__abs__().sum(1)[:k_out], PATH_STEP)
    k = np.arange(k_out, k_out + 200)
    assert np.abs(lateral_offset(path, base, k)).max() == pytest.approx(3.5, abs=1e-3)
    with pytest.raises(ValueError, match="does not fit"):
        shifted_path(base, target, base.length + 10.0, None)


def test_time_to_cover_ramps_up_at_the_given_acceleration_then_holds_the_top_speed() -> None:
    assert time_to_cover(8.0, 0.0, 10.0, 1.0) == pytest.approx(4.0)  # d = a t^2 / 2
    # 2 s to reach 4 m/s over 4 m, then 96 m at 4 m/s
    assert time_to_cover(100.0, 0.0, 4.0, 2.0) == pytest.approx(2.0 + 24.0)
    assert time_to_cover(30.0, 10.0, 5.0, 1.0) == pytest.approx(3.0)  # faster than the top
    assert time_to_cover(-1.0, 3.0, 5.0, 1.0) == 0.0


def _overtake(oncoming_gap: float | None) -> tuple[Simulation, list[Actor]]:
    """A single-lane road, a car stopped in the ego's lane, and maybe one oncoming car
    ``oncoming_gap`` metres beyond the obstacle, all on straight paths."""
    lane, oncoming_lane = _straight(-1.75), _straight(1.75, backwards=True)
    s_out = OBSTACLE_AT - 2.3 - 3.0 - SHIFT_LENGTH
    s_back = OBSTACLE_AT + 2.3 + 3.0
    path = shifted_path(lane, oncoming_lane, s_out, s_back)
    ego = _car("ego", VEHICLE, path=path, s=EGO_START, speed=8.0, desired_speed=9.0)
    xy, heading = lane.pose(OBSTACLE_AT)
    parked = _car("stopped", STATIC, static_pose=(float(xy[0]), float(xy[1]), float(heading)))
    actors = [ego, parked]
    if oncoming_gap is not None:
        s = oncoming_lane.length - (OBSTACLE_AT + oncoming_gap)
        actors.append(
            _car(
                "oncoming", VEHICLE, path=oncoming_lane, s=s, speed=9.0, desired_speed=9.0, rank=0.5
            )
        )
    zone = (s_out, s_back + SHIFT_LENGTH)
    streams = [(i, a.path) for i, a in enumerate(actors) if i and a.kind == VEHICLE]
    gate = gate_for(
        "static_obstacle", path, zone, streams, 2.3, min_offset=1.0, base=lane, s_gate=s_out
    )
    return Simulation(actors, gates=[gate]), actors


def _drive(sim: Simulation, actors: list[Actor], seconds: float) -> dict[str, np.ndarray]:
    size = np.array([a.size for a in actors])
    xy, others, speed, hits = [], [], [], 0
    for _ in range(int(seconds * SIM_HZ)):
        st = sim.state()
        corners = box_corners(st.xy, st.yaw, size[:, 0], size[:, 1])
        hits += int(overlaps(corners[0], corners[1:], 0.0).sum())
        xy.append(st.xy[0].copy())
        others.append(st.xy[1:].copy())
        speed.append(st.speed[0])
        sim.step(1.0 / SIM_HZ, st.xy[0])
    return {"xy": np.array(xy), "others": np.array(others), "speed": np.array(speed), "hits": hits}


def test_the_ego_pulls_out_round_a_stopped_car_at_once_when_the_oncoming_lane_is_free() -> None:
    sim, actors = _overtake(oncoming_gap=None)
    run = _drive(sim, actors, 20.0)
    assert run["hits"] == 0
    assert run["speed"].min() > 2.0  # never stops
    assert run["xy"][:, 1].max() == pytest.approx(1.75, abs=0.05)  # in the oncoming lane
    assert run["xy"][-1, 0] > OBSTACLE_AT - PATH_EXTENSION + 20.0  # past it, back in lane
    assert run["xy"][-1, 1] == pytest.approx(-1.75, abs=0.05)


def test_the_ego_waits_behind_a_stopped_car_until_the_oncoming_car_has_passed() -> None:
    sim, actors = _overtake(oncoming_gap=100.0)
    run = _drive(sim, actors, 30.0)
    assert run["hits"] == 0
    obstacle_x = OBSTACLE_AT - PATH_EXTENSION
    oncoming_x = run["others"][:, 1, 0]
    out = np.flatnonzero(run["xy"][:, 1] > -1.0)  # steps with the ego pulled out
    assert len(out) > 0 and run["xy"][-1, 0] > obstacle_x + 20.0  # it did pass in the end
    assert oncoming_x[out[0]] < obstacle_x - 10.0, "pulled out before the oncoming car passed"
    assert run["speed"].min() < 0.1  # it stood behind the obstacle meanwhile
    assert run["xy"][run["speed"] < 0.1, 0].max() < obstacle_x - 10.0


def test_a_gate_lets_a_merging_ego_in_ahead_of_a_far_follower_but_not_a_near_one() -> None:
    gate = Gate("merge_gap", 100.0, 130.0, (100.0, 120.0), [Conflict(1, 100.0, 120.0, along=True)])
    s, v = np.array([95.0, 0.0]), np.array([0.0, 10.0])
    v_des, front, length = np.array([10.0, 10.0]), np.array([2.3, 2.3]), np.array([4.6, 4.6])
    none = np.zeros(2), np.full(2, np.inf)
    times = (2.0, 6.0)  # the ego enters in 2 s, clears in 6 s
    s[1] = 100.0 - 2.3 - 10.0 * 7.0  # 7 s away: after entry + headway + margin (6.5 s)
    assert gate.clear(times, s, v, v_des, front, length, *none, 1.6)
    s[1] = 100.0 - 2.3 - 10.0 * 6.0  # 6 s away: too close
    assert not gate.clear(times, s, v, v_des, front, length, *none, 1.6)
    gate.conflicts[0].along = False  # crossing traffic: the ego clears it in 6 s (+ 2.5 s)
    s[1] = 100.0 - 2.3 - 10.0 * 8.0
    assert not gate.clear(times, s, v, v_des, front, length, *none, 1.6)
    s[1] = 100.0 - 2.3 - 10.0 * 9.0
    assert gate.clear(times, s, v, v_des, front, length, *none, 1.6)
    # a red light before the stretch holds a near vehicle long enough
    s[1] = 100.0 - 2.3 - 10.0
    assert not gate.clear(times, s, v, v_des, front, length, *none, 1.6)
    held = np.array([0.0, 9.0]), np.array([np.inf, 95.0])
    assert gate.clear(times, s, v, v_des, front, length, *held, 1.6)


def _first_scenes(seed: int, limit: int) -> dict[str, int]:
    found: dict[str, int] = {}
    for index in range(limit):
        for name in build_scene(seed, index).scenarios:
            if name in MANOEUVRES:
                found.setdefault(name, index)
        if len(found) == len(MANOEUVRES):
            break
    return found


@pytest.mark.slow  # CI keeps the hand-built manoeuvres and test_scenarios' 10-scene expert check
def test_every_manoeuvre_of_the_catalogue_occurs_and_its_expert_never_collides() -> None:
    found = _first_scenes(seed=5, limit=40)
    assert set(found) == set(MANOEUVRES)
    for name, index in found.items():
        setup = build_scene(5, index)
        ids = [a.instance_id for a in setup.actors]
        assert len(set(ids)) == len(ids), f"{name} (scene {index}): an instance id repeats"
        hits = expert_collisions(setup, 230)
        assert not hits, f"{name} (scene {index}): the expert ego collided: {hits[:3]}"
