"""``scripts/ego_predictability.py``: the re-simulation is the world's own, minus what it says."""

from __future__ import annotations

import copy

import numpy as np

from datamodules.world import build_scene
from tests.script_loading import load_script


def _scene_with_events():
    for index in range(20):
        sim = build_scene(0, index, 8).simulation
        if any(a.events for a in sim.actors):
            return sim
    raise AssertionError("no scene of seed 0 has a brake event")


def test_an_untouched_copy_replays_the_scene_exactly():
    script = load_script("ego_predictability")
    sim = build_scene(0, 1, 8).simulation
    for _ in range(7):
        sim.step(0.1, sim.state().xy[0])
    predicted = script.rollout(copy.deepcopy(sim), 3)
    truth = script.rollout(sim, 3)
    assert np.array_equal(predicted, truth)


def test_only_events_under_way_survive_and_only_when_asked():
    script = load_script("ego_predictability")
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
    script = load_script("ego_predictability")
    errors = script.scene_errors(0, 0, samples=5)
    for per_keyframe in errors.values():
        assert len(per_keyframe) == 4  # the last keyframe has no future
        table = np.stack(per_keyframe)
        assert table.shape == (4, 6)
        assert np.isnan(table[3, 1:]).all() and np.isfinite(table[3, 0])
        assert (table[np.isfinite(table)] >= 0).all()


def test_the_ego_alone_starts_where_and_as_fast_as_the_ego_is():
    script = load_script("ego_predictability")
    sim = build_scene(0, 2, 8).simulation
    for _ in range(6):
        sim.step(0.1, sim.state().xy[0])
    alone = script.ego_alone(sim)
    assert len(alone.actors) == 1 and alone.time == sim.time
    assert np.allclose(alone.state().xy[0], sim.state().xy[0]) and alone.v[0] == sim.v[0]
