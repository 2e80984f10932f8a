"""Bench2Drive's scores: route score, driving score, success, abilities, per km, JSON."""

from __future__ import annotations

import numpy as np
import pytest

from ma2t_pl.closed_loop.collisions import CollisionFilter
from ma2t_pl.closed_loop.controller import PIDController
from ma2t_pl.closed_loop.frames import world_to_lidar
from ma2t_pl.closed_loop.progress import RouteProgress
from ma2t_pl.closed_loop.scoring import (
    Infraction,
    InfractionKind,
    RouteResult,
    ability_rates,
    bench2drive_record,
    driving_score,
    infraction_penalty,
    infractions_per_km,
    is_success,
    passes_traffic_signs,
    results_from_json,
    results_to_json,
    route_score,
    success_rate,
    summary,
)
from ma2t_pl.closed_loop.vehicle import VehicleState, step

K = InfractionKind


def bench2drive_route_scores(events: list[tuple[str, float]]) -> tuple[float, float, float]:
    """A transcription of ``StatisticsManager.compute_route_statistics``' scoring loop.

    ``events``: (Bench2Drive event name, value) in criteria order; the value is the route
    completion for ``ROUTE_COMPLETION`` and the percentage for the percentage events.
    """
    penalty_value = {
        "COLLISION_PEDESTRIAN": 0.5,
        "COLLISION_VEHICLE": 0.6,
        "COLLISION_STATIC": 0.65,
        "TRAFFIC_LIGHT_INFRACTION": 0.7,
        "STOP_INFRACTION": 0.8,
        "SCENARIO_TIMEOUT": 0.7,
        "YIELD_TO_EMERGENCY_VEHICLE": 0.7,
    }
    penalty_perc = {
        "OUTSIDE_ROUTE_LANES_INFRACTION": (0, "increases"),
        "MIN_SPEED": (0.7, "unused"),
    }
    score_penalty, score_route = 1.0, 0.0
    for name, value in events:
        if name in penalty_value:
            score_penalty *= penalty_value[name]
        elif name in penalty_perc:
            p, kind = penalty_perc[name]
            if kind == "increases":
                score_penalty *= 1 - (1 - p) * value / 100
        elif name == "ROUTE_COMPLETION":
            score_route = value
    return (
        round(score_route, 6),
        round(score_penalty, 6),
        round(max(score_route * score_penalty, 0.0), 6),
    )


def scripted_route() -> RouteResult:
    """A 200 m straight route driven for 15 s at 8 m/s by the controller and the bicycle.

    Its box touches a parked car's for several steps around x = 40 m (one collision), and it runs
    a red light at x = 80 m; the run ends before the goal, so completion is below 100.
    """
    route = np.stack([np.arange(0.0, 201.0, 1.0), np.zeros(201)], -1)
    progress, collisions, controller = RouteProgress(route), CollisionFilter(), PIDController()
    state, infractions, dt, ran_light = VehicleState(0.0, 0.0, 0.0, 8.0), [], 0.05, False
    for k in range(round(15.0 / dt)):
        t = (k + 1) * dt
        plan = world_to_lidar(
            np.stack([state.x + 4.0 * np.arange(1, 7), np.zeros(6)], -1), state.pose
        )
        c = controller.step(plan, state.speed)
        state = step(state, c.steer, c.throttle, c.brake, dt)
        centre = state.centre()
        progress.update(centre)
        contacts = [("scene/parked_3", "vehicle")] if 39.0 < centre[0] < 42.0 else []
        infractions += collisions.step(t, centre, state.speed, contacts)
        if centre[0] > 80.0 and not ran_light:
            infractions.append(Infraction(K.RED_LIGHT, t, (float(centre[0]), float(centre[1]))))
            ran_light = True
    return RouteResult(
        route_id="7",
        abilities=("traffic_signs",),
        length_m=progress.length_m,
        completion=progress.completion,
        infractions=tuple(infractions),
        first_junction_m=70.0,
        scenario="signalised_junction",
        duration_s=15.0,
    )


def test_scripted_collision_and_red_light_score_as_bench2drive():
    """One vehicle collision and one red light: completion x 0.6 x 0.7, Bench2Drive's numbers."""
    result = scripted_route()
    assert [i.kind for i in result.infractions] == [K.COLLISION_VEHICLE, K.RED_LIGHT]
    assert result.infractions[0].other_actor == "scene/parked_3"
    assert 0.0 < result.completion < 100.0
    events = [("COLLISION_VEHICLE", 0), ("TRAFFIC_LIGHT_INFRACTION", 0)]
    _, penalty, composed = bench2drive_route_scores(
        events + [("ROUTE_COMPLETION", result.completion)]
    )
    assert infraction_penalty(result) == pytest.approx(0.6 * 0.7)
    assert round(infraction_penalty(result), 6) == penalty
    assert route_score(result) == composed == round(result.completion * 0.6 * 0.7, 6)
    assert not is_success(result)
    record = bench2drive_record(result, 0)
    assert record["scores"]["score_composed"] == composed
    assert record["status"] == "Failed"
    assert len(record["infractions"]["collisions_vehicle"]) == 1


def route(rid: str, completion: float = 100.0, *kinds: InfractionKind, **kw) -> RouteResult:
    kw.setdefault("abilities", ("merging",))
    return RouteResult(
        route_id=rid,
        length_m=kw.pop("length_m", 500.0),
        completion=completion,
        infractions=tuple(Infraction(k, 1.0, (0.0, 0.0)) for k in kinds),
        **kw,
    )


def test_every_penalty_and_the_off_route_share():
    """Each event multiplies in its factor; the off-route share scales like lost completion."""
    kinds = [
        K.COLLISION_PEDESTRIAN,
        K.COLLISION_VEHICLE,
        K.COLLISION_LAYOUT,
        K.RED_LIGHT,
        K.STOP_SIGN,
        K.SCENARIO_TIMEOUT,
        K.YIELD_EMERGENCY_VEHICLE,
    ]
    factors = [0.5, 0.6, 0.65, 0.7, 0.8, 0.7, 0.7]
    for kind, factor in zip(kinds, factors, strict=True):
        assert route_score(route("1", 80.0, kind)) == pytest.approx(80.0 * factor)
    assert route_score(route("1", 80.0, K.RED_LIGHT, K.RED_LIGHT)) == pytest.approx(80 * 0.49)
    for kind in (K.MIN_SPEED, K.ROUTE_DEVIATION, K.VEHICLE_BLOCKED, K.ROUTE_TIMEOUT):
        assert route_score(route("1", 80.0, kind)) == 80.0  # no factor
    off = route("1", 90.0, K.STOP_SIGN, outside_route_percent=25.0, outside_route_m=10.0)
    expected = bench2drive_route_scores(
        [("STOP_INFRACTION", 0), ("OUTSIDE_ROUTE_LANES_INFRACTION", 25.0), ("ROUTE_COMPLETION", 90)]
    )[2]
    assert route_score(off) == expected == pytest.approx(90.0 * 0.8 * 0.75)


def test_success_needs_full_completion_and_no_infraction():
    assert is_success(route("1", 100.0))
    assert is_success(route("1", 100.0, K.MIN_SPEED))  # the one exception
    assert not is_success(route("1", 99.99))
    assert not is_success(route("1", 100.0, K.STOP_SIGN))
    assert not is_success(route("1", 100.0, K.ROUTE_TIMEOUT))  # listed, so not a success
    assert not is_success(route("1", 100.0, outside_route_percent=0.1, outside_route_m=0.4))
    assert bench2drive_record(route("1", 100.0), 0)["status"] == "Perfect"
    assert bench2drive_record(route("1", 100.0, K.MIN_SPEED), 0)["status"] == "Completed"


def test_driving_score_and_success_rate_count_missing_routes_as_zero():
    results = [route("1", 100.0), route("2", 50.0, K.COLLISION_VEHICLE)]
    assert driving_score(results) == pytest.approx((100.0 + 30.0) / 2)
    assert driving_score(results, total_routes=4) == pytest.approx((100.0 + 30.0) / 4)
    assert success_rate(results) == 0.5
    assert success_rate(results, total_routes=4) == 0.25
    with pytest.raises(ValueError):
        driving_score(results, total_routes=1)
    with pytest.raises(ValueError):
        driving_score([route("1"), route("1")])
    s = summary(results, total_routes=4)
    assert s["route_completion"] == pytest.approx(150.0 / 4)
    assert s["routes_run"] == 2 and s["routes_expected"] == 4


def test_traffic_sign_rule_on_a_hand_made_case():
    """A failed traffic-sign route still counts for traffic signs once past its first junction
    + 8 m with no red light and no stop infraction; other abilities get no second chance."""
    common = dict(abilities=("traffic_signs", "emergency_brake"), length_m=200.0)
    # junction at 100 m: the bar is (100 + 8) / 200 = 54 % completion
    crashed_after = route("1", 60.0, K.COLLISION_VEHICLE, first_junction_m=100.0, **common)
    crashed_before = route("2", 50.0, K.COLLISION_VEHICLE, first_junction_m=100.0, **common)
    ran_red = route("3", 100.0, K.RED_LIGHT, first_junction_m=100.0, **common)
    at_the_bar = route("4", 54.0, K.COLLISION_LAYOUT, first_junction_m=100.0, **common)
    perfect = route("5", 100.0, first_junction_m=100.0, **common)
    assert passes_traffic_signs(crashed_after)
    assert not passes_traffic_signs(crashed_before)
    assert not passes_traffic_signs(ran_red)
    assert not passes_traffic_signs(at_the_bar)  # strictly beyond, as Bench2Drive's '>'
    rates = ability_rates([crashed_after, crashed_before, ran_red, at_the_bar, perfect])
    assert rates["traffic_signs"] == pytest.approx(2 / 5)
    assert rates["emergency_brake"] == pytest.approx(1 / 5)
    assert rates["merging"] is None  # no routes: undefined, left out of the mean
    assert rates["mean"] == pytest.approx((2 / 5 + 1 / 5) / 2)
    with pytest.raises(ValueError):
        ability_rates([route("6", 10.0, K.RED_LIGHT, abilities=("traffic_signs",))])


def test_infractions_per_km():
    """Counts over the km completed; the off-route entry is km driven outside the lanes."""
    results = [
        route("1", 100.0, K.COLLISION_VEHICLE, length_m=1000.0),
        route(
            "2",
            50.0,
            K.RED_LIGHT,
            K.RED_LIGHT,
            length_m=2000.0,
            outside_route_m=300.0,
            outside_route_percent=30.0,
        ),
    ]
    per_km = infractions_per_km(results)  # 1 + 1 km completed
    assert per_km["collisions_vehicle"] == pytest.approx(0.5)
    assert per_km["red_light"] == pytest.approx(1.0)
    assert per_km["stop_infraction"] == 0.0
    assert per_km["outside_route_lanes"] == pytest.approx(0.3)


def test_json_round_trip():
    results = [
        scripted_route(),
        route(
            "2",
            42.5,
            K.COLLISION_PEDESTRIAN,
            abilities=("give_way", "merging"),
            outside_route_percent=3.0,
            outside_route_m=6.0,
            extra={"seed": 3, "attack": "uap"},
        ),
    ]
    text = results_to_json(results)
    assert results_from_json(text) == results
    assert results_to_json(results_from_json(text)) == text


def test_rejects_bad_results():
    with pytest.raises(ValueError):
        route("1", 101.0)
    with pytest.raises(ValueError):
        route("1", 50.0, abilities=("flying",))
