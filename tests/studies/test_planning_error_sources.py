"""``studies/planning_error_sources.py``: every keyframe gets one tag of what its next 3 s bring."""

from __future__ import annotations

from tests.studies.loading import load_study

script = load_study("planning_error_sources")


def test_a_light_turning_on_the_approach_is_tagged_before_it_turns():
    # scene 3 of seed 0: the ego cruises towards a light that turns red on its approach
    tags = script.horizon_tags(seed=0, index=3)
    assert len(tags) == 20 and set(tags) <= set(script.TAGS)
    assert tags[0] == "steady"  # a free road, nothing changes within 3 s
    first = tags.index("light_change")
    assert all(t == "steady" for t in tags[:first])  # nothing earlier announces the change
    assert tags == script.horizon_tags(seed=0, index=3)  # deterministic
