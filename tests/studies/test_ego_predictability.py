"""``studies/ego_predictability.py``: the re-simulation is the world's own, minus what it says."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from datamodules.synthetic.driver_model import idm_acceleration
from datamodules.synthetic.world import build_scene
from tests.studies.loading import load_study


def _scene_with_events():
    for index in range(20):
        sim = build_scene(0, index, 8).simulation
        if any(a.events for a in sim.actors):
            return sim
    raise AssertionError("no scene of seed 0 has a brake event")


def test_an_untouched_copy_replays_the_scene_exactly():
    script = load_study("ego_predictability")
    sim = build_scene(0, 1, 8).simulation
    for _ in range(7):
        sim.step(0.1, sim.state().xy[0])
    predicted = script.rollout(copy.deepcopy(sim), 3)
    truth = script.rollout(sim, 3)
    assert np.array_equal(predicted, truth)


def test_only_events_under_way_survive_and_only_when_asked():
    script = load_study("ego_predictability")
    sim = _scene_with_events()
    actor = next(a for a in sim.actors if a.events)
    t0, t1, factor = actor.events[0]
    sim.actors[0].events = [(t0, t1, factor)]  # the ego too, to see it kept and dropped
    sim.time = t0 + 0.01  # under way
    kept = script.without_events(sim, keep_ongoing=True)
    dropped = script.without_events(sim, keep_ongoing=False)
    assert kept.actors[0].events == [(t0, t1, factor)]
    assert all(not a.events for a in dropped.actors)
    sim.time = t0 - 0.01  # not begun yet: unknown to both
    assert script.without_events(sim, keep_ongoing=True).actors[0].events == []
    assert sim.actors[0].events == [(t0, t1, factor)]  # the original is untouched


def test_errors_cover_the_plan_horizon_and_stop_at_the_scene_end():
    script = load_study("ego_predictability")
    errors = script.scene_errors(0, 0, samples=5)
    for per_keyframe in errors.values():
        assert len(per_keyframe) == 4  # the last keyframe has no future
        table = np.stack(per_keyframe)
        assert table.shape == (4, 6)
        assert np.isnan(table[3, 1:]).all() and np.isfinite(table[3, 0])
        assert (table[np.isfinite(table)] >= 0).all()


def test_the_ego_alone_starts_where_and_as_fast_as_the_ego_is():
    script = load_study("ego_predictability")
    sim = build_scene(0, 2, 8).simulation
    for _ in range(6):
        sim.step(0.1, sim.state().xy[0])
    alone = script.ego_alone(sim)
    assert len(alone.actors) == 1 and alone.time == sim.time
    assert np.allclose(alone.state().xy[0], sim.state().xy[0]) and alone.v[0] == sim.v[0]


def test_the_desired_speed_read_back_is_the_one_the_idm_drove_by():
    script = load_study("ego_predictability")
    for speed, wanted, gap, lead in [(10.0, 14.0, np.inf, 0.0), (6.0, 9.0, 25.0, 5.0)]:
        accel = float(idm_acceleration(np.array(speed), np.array(wanted), np.array(gap), lead))
        assert script.desired_speed(speed, accel, gap, lead) == pytest.approx(wanted, rel=1e-9)
    # standing, or braking harder than any desired speed explains: assume the road is free
    assert script.desired_speed(0.2, 0.0, np.inf, 0.0) == script.MAX_DESIRED_SPEED
    assert script.desired_speed(8.0, -8.0, 5.0, 0.0) == script.MAX_DESIRED_SPEED


def _ego_alone_after(index: int, steps: int):
    sim = build_scene(0, index, 8).simulation
    for _ in range(steps):
        sim.step(0.1, sim.state().xy[0])
    return load_study("ego_predictability").ego_alone(sim)


def test_following_no_one_on_a_clear_road_is_the_ego_driving_alone():
    script = load_study("ego_predictability")
    for index in range(3):
        alone = _ego_alone_after(index, 6)
        ahead = copy.deepcopy(alone)
        ahead.step(0.1, ahead.state().xy[0])
        view = script.lead_view(alone, alone.v.copy(), float((ahead.v[0] - alone.v[0]) * 10))
        assert not np.isfinite(view.gap)
        followed = script.follow_lead(alone, view, 6, lead_accel=False)
        assert np.allclose(followed, script.rollout(copy.deepcopy(alone), 6), atol=1e-9)


def test_a_slower_obstacle_ahead_makes_the_follower_cover_less_ground():
    script = load_study("ego_predictability")
    alone = _ego_alone_after(0, 6)
    free = script.LeadView(float(alone.s[0]), float(alone.v[0]), 0.5, np.inf, 0.0, 0.0)
    behind = replace(free, gap=15.0, lead_speed=2.0)
    braking = replace(behind, lead_accel=-2.0)
    travelled = [
        np.linalg.norm(
            np.diff(script.follow_lead(alone, v, 6, lead_accel=True), axis=0), axis=1
        ).sum()
        for v in (free, behind, braking)
    ]
    assert travelled[0] > travelled[1] > travelled[2]


def test_perception_errors_are_reproducible_and_leave_a_clear_road_alone():
    script = load_study("ego_predictability")
    noise = ((0.0, 0.0), (0.85, 1.9))
    first = script.scene_errors(0, 1, samples=6, perception_noise=noise)
    again = script.scene_errors(0, 1, samples=6, perception_noise=noise)
    noisy = script.noise_name(0.85, 1.9)
    assert np.array_equal(np.stack(first[noisy]), np.stack(again[noisy]), equal_nan=True)
    exact = np.stack(first["one_lead"])
    assert np.array_equal(np.stack(first[script.noise_name(0.0, 0.0)]), exact, equal_nan=True)
    rng = np.random.default_rng(0)
    clear = script.LeadView(10.0, 8.0, 0.0, np.inf, 0.0, 0.0)
    assert script.perceived(clear, 1.0, 1.0, rng) is clear


def test_a_malformed_perception_noise_is_refused_by_name(capsys):
    script = load_study("ego_predictability")
    with pytest.raises(SystemExit):
        script.main(["--perception-noise", "0.4-1.0"])
    assert "--perception-noise" in capsys.readouterr().err
