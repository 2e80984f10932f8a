"""The closed loop on the synthetic world: the expert drives cleanly, scripted infractions are
scored as Bench2Drive scores them, runs repeat exactly, and models see the data's layout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from datamodules.spec import ABILITIES, CAMERA_NAMES, DEFAULT_IMAGE_SIZE, PLAN_STEPS
from datamodules.synthetic.agents import PEDESTRIAN, STATIC, VEHICLE, Actor, Simulation
from datamodules.synthetic.roads import PATH_EXTENSION, resample
from datamodules.synthetic.traffic_control import TRAFFIC_LIGHT, SignalPlan, line_crossing
from ma2t_pl.closed_loop.frames import world_to_lidar
from ma2t_pl.closed_loop.policies import (
    ConstantVelocityPolicy,
    ExpertPolicy,
    ModelPolicy,
    Policy,
    arc_plan,
)
from ma2t_pl.closed_loop.route_setup import Route, build_route, route_from_setup
from ma2t_pl.closed_loop.routes import DEFAULT_ROUTES, SMOKE_ROUTES
from ma2t_pl.closed_loop.scoring import PENALTIES, InfractionKind, route_score
from ma2t_pl.closed_loop.sensing import LIDAR_AHEAD
from ma2t_pl.closed_loop.simulator import ClosedLoop

RED_ROUTE = SMOKE_ROUTES[1]  # crosses a signalised junction's stop line 52 m after its start


class LanePolicy(Policy):
    """A scripted driver: the lane centre ahead at a constant speed, blind to everything."""

    name = "lane"

    def __init__(self, speed: float) -> None:
        self.speed = speed

    def plan(self, obs):
        loop = obs.loop
        s, _ = loop.projector.project(obs.ego.centre())
        lidar_s = s - (1.3 - LIDAR_AHEAD)  # the lidar origin is 0.36 m behind the box centre
        t = np.arange(1, PLAN_STEPS + 1) * 0.5
        points = loop.route.ego_path.pose(lidar_s + self.speed * t)[0]
        return world_to_lidar(points, obs.lidar_pose)


def only(route: Route, actors: list[Actor], controls: list) -> Route:
    """``route`` with a scene of the ego and ``actors`` only, and only ``controls``."""
    ego = route.setup.actors[0]
    everyone = [ego, *actors]
    setup = dataclasses.replace(
        route.setup,
        actors=everyone,
        simulation=Simulation(everyone, controls, {}),
        controls=controls,
    )
    return dataclasses.replace(route, setup=setup)


@pytest.fixture(scope="module")
def red_route() -> Route:
    return build_route(RED_ROUTE)


def test_the_expert_drives_a_short_route_without_infraction():
    spec = SMOKE_ROUTES[0]
    result = ClosedLoop(build_route(spec)).run(ExpertPolicy()).result
    assert result.completion == 100.0
    assert result.infractions == ()
    assert result.outside_route_m == 0.0
    assert route_score(result) == 100.0
    assert result.duration_s < spec.duration_s + 3.0  # about the world's own expert's time


@pytest.mark.parametrize(
    ("category", "kind", "infraction"),
    [
        ("movable_object.barrier", STATIC, InfractionKind.COLLISION_LAYOUT),
        ("human.pedestrian.adult", PEDESTRIAN, InfractionKind.COLLISION_PEDESTRIAN),
        ("vehicle.car", VEHICLE, InfractionKind.COLLISION_VEHICLE),
    ],
)
def test_a_scripted_collision_is_one_infraction_of_the_other_partys_kind(
    red_route, category, kind, infraction
):
    # one road user standing in the ego's lane 25 m ahead, nothing else, no traffic control;
    # the scripted driver goes through it at 8 m/s (no physics: the boxes overlap for a while)
    path = red_route.ego_path
    s = red_route.s_start + 25.0
    xy, heading = path.pose(s)
    if kind == VEHICLE:  # standing on the ego's own lane
        other = Actor("test/other", category, (1.95, 4.62, 1.73), kind, path=path, s=s)
    elif kind == PEDESTRIAN:  # a walker who stands (desired speed 0) on its crossing path
        normal = np.array([-np.sin(heading), np.cos(heading)])
        walk = resample(xy + normal * np.linspace(0.0, 3.0, 10)[:, None])
        other = Actor("test/other", category, (0.67, 0.73, 1.77), kind, path=walk, s=PATH_EXTENSION)
    else:
        other = Actor("test/other", category, (2.53, 0.5, 0.98), kind, static_pose=(*xy, heading))
    route = only(red_route, [other], [])
    result = ClosedLoop(route).run(LanePolicy(8.0)).result
    assert [i.kind for i in result.infractions] == [infraction]
    hit = result.infractions[0]
    assert hit.other_actor == "test/other"
    # the ego's front (2.04 m ahead of its centre) meets the other's near side
    assert 22.0 / 8.0 - 0.5 < hit.time < 25.0 / 8.0 + 0.5
    assert result.completion == 100.0
    assert route_score(result) == pytest.approx(100.0 * PENALTIES[infraction])


def first_light(route: Route):
    lights = [
        (line_crossing(route.ego_path, c), c)
        for c in route.setup.controls
        if c.kind == TRAFFIC_LIGHT and line_crossing(route.ego_path, c) is not None
    ]
    return min((s, c) for s, c in lights if s > route.s_start)[1]


def test_a_scripted_red_light_run_is_one_infraction(red_route):
    light = first_light(red_route)
    controls = [c for c in red_route.setup.controls if c.junction == light.junction]
    red = SignalPlan((5.0, 60.0), 8.5)  # the route's phase group red for the first 64.5 s
    controls = [dataclasses.replace(c, plan=red) for c in controls]
    route = only(red_route, [], controls)
    result = ClosedLoop(route).run(LanePolicy(8.0)).result
    assert [i.kind for i in result.infractions] == [InfractionKind.RED_LIGHT]
    assert result.infractions[0].other_actor == light.token
    assert route_score(result) == pytest.approx(70.0)
    # the expert stops for the same red light and waits until its time is up
    result = ClosedLoop(route).run(ExpertPolicy()).result
    kinds = [i.kind for i in result.infractions]
    assert InfractionKind.RED_LIGHT not in kinds
    assert kinds == [InfractionKind.ROUTE_TIMEOUT]


def test_two_runs_give_the_same_result(red_route):
    a = ClosedLoop(red_route).run(ConstantVelocityPolicy()).result
    b = ClosedLoop(red_route).run(ConstantVelocityPolicy()).result
    assert a == b
    assert (
        a.to_dict()
        == ClosedLoop(build_route(RED_ROUTE)).run(ConstantVelocityPolicy()).result.to_dict()
    )


def test_the_constant_velocity_plan_extrapolates_speed_and_yaw_rate():
    straight = arc_plan(10.0, 0.0, LIDAR_AHEAD)
    assert np.allclose(straight[:, 0], 0.0)
    assert np.allclose(straight[:, 1], 5.0 * np.arange(1, 7))
    left = arc_plan(10.0, 0.2, LIDAR_AHEAD)
    assert (left[1:, 0] < 0).all()  # a left turn: lidar x (right) negative
    spacing = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], left]), axis=0), axis=1)
    assert np.allclose(spacing, 5.0, atol=0.05)


class Recorder(ModelPolicy):
    """Runs the model on every observation, keeps the batches, drives by the lane."""

    def __init__(self, model) -> None:
        super().__init__(model, "tiny")
        self.batches: list[dict] = []
        self.plans: list[np.ndarray] = []

    def plan(self, obs):
        self.batches.append(obs.batch)
        self.plans.append(super().plan(obs))
        return LanePolicy(8.0).plan(obs)


@pytest.mark.parametrize("history", [0, 1])
def test_a_model_gets_the_data_layout_and_its_own_history(red_route, history):
    from ma2t_pl.models import UniADMini

    torch.manual_seed(0)
    model = UniADMini(dim=16, bev_size=(8, 8), num_queries=8, num_map_queries=4, history=history)
    policy = Recorder(model)
    assert policy.history == history
    short = dataclasses.replace(red_route, points=red_route.points[:12])  # about 1.5 s
    result = ClosedLoop(short).run(policy).result
    assert result.completion == 100.0
    assert len(policy.batches) >= 2
    assert all(p.shape == (PLAN_STEPS, 2) and np.isfinite(p).all() for p in policy.plans)
    first = policy.batches[0]
    w, h = DEFAULT_IMAGE_SIZE
    assert first["img"].shape == (1, len(CAMERA_NAMES), 3, h, w)
    assert first["img"].dtype == np.float32 and 0.0 <= first["img"].min() <= first["img"].max() <= 1
    assert first["lidar2img"].shape == (1, len(CAMERA_NAMES), 4, 4)
    assert first["ego_status"].shape == (1, 4) and first["command"].shape == (1,)
    # the images are the scene's: the front camera sees the road (grey asphalt below the horizon)
    assert first["img"][0, 0, :, -10:].std() > 0.0
    if history:
        assert first["prev_img"].shape == (1, 1, len(CAMERA_NAMES), 3, h, w)
        assert not first["prev_valid"].any()
        assert np.array_equal(first["prev_img"][0, 0], first["img"][0])
        second = policy.batches[1]
        assert second["prev_valid"].all()
        assert np.array_equal(second["prev_img"][0, 0], first["img"][0])
        # the previous lidar frame, seen from this one: behind the car by what it drove
        moved = second["prev2lidar"][0, 0][:2, 3]
        assert moved[1] <= 0.0
    else:
        assert "prev_img" not in first


def test_the_smoke_routes_abilities_are_the_worlds():
    for spec in SMOKE_ROUTES:
        route = build_route(spec)
        assert route.abilities == spec.abilities
        if "traffic_signs" in spec.abilities:  # Bench2Drive's traffic-sign rule needs it
            assert 0.0 < route.first_junction_m < route.length_m


@pytest.mark.slow
def test_the_default_routes_abilities_are_the_worlds():
    assert len(DEFAULT_ROUTES) >= 40
    for spec in DEFAULT_ROUTES:
        route = build_route(spec)
        assert route.abilities == spec.abilities, spec.route_id
        if "traffic_signs" in spec.abilities:
            assert route.first_junction_m is not None, spec.route_id
        assert 20.0 <= spec.duration_s <= 60.0
        assert spec.seed != 0
    for ability in ABILITIES:
        assert sum(ability in r.abilities for r in DEFAULT_ROUTES) >= 8, ability


@pytest.mark.slow
def test_the_expert_scores_at_least_95_on_the_default_routes():
    from ma2t_pl.closed_loop.runner import PolicySpec, row_summary, run_routes

    results = run_routes(DEFAULT_ROUTES, PolicySpec("expert", "expert"), workers=2, progress=False)
    assert row_summary(results)["driving_score"] >= 95.0


def test_route_from_setup_is_build_route(red_route):
    again = route_from_setup(RED_ROUTE, red_route.setup)
    assert again.length_m == red_route.length_m
    assert np.array_equal(again.points, red_route.points)
