"""The scenario catalogue: situations only the cameras reveal, placed into a scene's traffic.

Each scenario belongs to one of Bench2Drive's abilities (``tools/ability_benchmark.py``):

* ``signalised_junction`` (traffic_signs): lights that cycle green / yellow / red; the ego
  stops on red, and on yellow when it can, and goes on green;
* ``stop_sign_junction`` (traffic_signs): the ego stops at the line, then waits for a gap in the
  crossroad, which has priority;
* ``red_light_runner`` (emergency_brake): a crossroad vehicle runs its red light just after the
  ego's light turns green;
* ``pedestrian_behind_parked`` (emergency_brake): someone steps out from in front of a parked
  vehicle into the ego's path;
* ``lead_hard_brake`` (emergency_brake): a vehicle ahead in the ego's lane brakes hard, its
  brake lamps lit.

and the manoeuvres of :mod:`datamodules.synthetic.maneuver_scenarios`: ``broken_down_vehicle`` and
``construction_zone`` (overtaking), ``parking_exit`` (merging), ``unprotected_left_turn``
(give way).

The world's own ego driver is the expert of every scenario: the same IDM and stop rules as all
traffic (:mod:`datamodules.synthetic.agents`, :mod:`datamodules.synthetic.traffic_control`), which
stop it for every obstacle in its corridor and every line that demands a stop.

Each keyframe is labelled by what binds the ego over its next 3 s (the planning horizon):
``tags`` lists the causes (``red_light``, ``pedestrian``, ...) and ``ability`` the first of them
in :data:`ABILITY_OF_TAG`'s order; a keyframe no cause binds is free driving.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datamodules.spec import STOP_RULE_NAMES, STOP_RULE_RED_LIGHT, STOP_RULE_STOP_SIGN
from datamodules.synthetic import maneuver_scenarios
from datamodules.synthetic.agents import COMFORT_DECEL, PEDESTRIAN, STATIC, VEHICLE, Actor
from datamodules.synthetic.maneuver_scenarios import Manoeuvre
from datamodules.synthetic.placement import Placement
from datamodules.synthetic.roads import PATH_STEP, Layout, resample
from datamodules.synthetic.scene_types import SampleScenario
from datamodules.synthetic.traffic_control import (
    GREEN,
    STOP_SIGN,
    TRAFFIC_LIGHT,
    SignalPlan,
    StopControl,
    line_crossing,
)

JUNCTION_P = 0.55  # chance of a route piece being a junction
FIRST_STRAIGHT = (25.0, 50.0)  # m of straight road before the first piece: reached in a 10 s scene
CATALOGUE: dict[str, str] = {
    "signalised_junction": "traffic_signs",
    "stop_sign_junction": "traffic_signs",
    "red_light_runner": "emergency_brake",
    "pedestrian_behind_parked": "emergency_brake",
    "lead_hard_brake": "emergency_brake",
    **maneuver_scenarios.CATALOGUE,
}
# cause tag -> ability, in priority order; tags absent here (lead_vehicle) are camera-decided
# but belong to no ability
ABILITY_OF_TAG: dict[str, str] = {
    **maneuver_scenarios.TAGS,
    "red_light": "traffic_signs",
    "yellow_light": "traffic_signs",
    "green_light": "traffic_signs",  # still standing in the reaction time after green
    "stop_sign": "traffic_signs",
    "red_light_runner": "emergency_brake",
    "pedestrian": "emergency_brake",
    "crossing_vehicle": "emergency_brake",
    "lead_braking": "emergency_brake",
}
CAMERA_TAGS = (*ABILITY_OF_TAG, "lead_vehicle")  # causes only the cameras show
RUNNER_P = 0.5
HIDDEN_PEDESTRIAN_P = 0.45
# of the scenes whose route meets a traffic light: the ego arrives at red and its green comes
# this many seconds after its estimated arrival, so the wait ends inside a short scene and the
# keyframes before the start show the light that decides it
RED_WAIT_P = 0.6
RED_WAIT = (1.5, 5.0)  # s
ARRIVAL_SPEED_SHARE = 0.85  # of the cruise speed: the estimate of the ego's mean approach speed
RED_WAIT_MIN_DISTANCE = 12.0  # m: a line nearer than this at the start cannot be stopped at


def _route_s(ego: Actor, xy: np.ndarray) -> float:
    return float(np.argmin(np.linalg.norm(ego.path.points - xy, axis=1)) * PATH_STEP)  # type: ignore[union-attr]


def _ahead(ego: Actor, controls: list[StopControl], reach: float) -> list[StopControl]:
    """The controls whose line the ego's route crosses within ``reach`` metres."""
    out = []
    for c in controls:
        s = line_crossing(ego.path, c)  # type: ignore[arg-type]
        if s is not None and ego.s < s < ego.s + reach:
            out.append(c)
    return out


def stage_red_wait(
    controls: list[StopControl],
    ego: Actor,
    cruise: float,
    duration: float,
    rng: np.random.Generator,
) -> None:
    """With ``RED_WAIT_P``, re-time the first traffic light on the ego's route, if the ego
    reaches it in ``duration`` with time to stop, so that the ego arrives at red and gets green
    ``RED_WAIT`` seconds later (the route's approach is group 0; every line of that junction
    shares the plan)."""
    ahead = [c for c in controls if c.kind == TRAFFIC_LIGHT]
    crossings = [(line_crossing(ego.path, c), c) for c in ahead]  # type: ignore[arg-type]
    crossings = [(s, c) for s, c in crossings if s is not None and s > ego.s]
    if not crossings or rng.random() >= RED_WAIT_P:
        return
    s_line, first = min(crossings, key=lambda sc: sc[0])
    speed = ARRIVAL_SPEED_SHARE * cruise
    # at that speed until it must brake, then a comfortable stop: half the speed over that time
    arrival = (s_line - ego.s) / speed + speed / (2 * COMFORT_DECEL)
    if s_line - ego.s < RED_WAIT_MIN_DISTANCE or arrival + RED_WAIT[0] > duration:
        return
    plan = first.plan
    assert plan is not None
    green_at = arrival + float(rng.uniform(*RED_WAIT))
    staged = SignalPlan(plan.green, float(-green_at % plan.cycle))
    for c in controls:
        if c.junction == first.junction:
            c.plan = staged


def place(
    scene: Placement, duration: float, planned: maneuver_scenarios.Plan
) -> tuple[list[str], list[Manoeuvre]]:
    """Add the scenario actors to the scene's spawner (a manoeuvre may also change the ego's
    path and start); returns the names of the scenarios placed and the manoeuvres among them."""
    sp, layout, controls, ego, cruise = (
        scene.spawner, scene.layout, scene.controls, scene.ego, scene.cruise
    )  # fmt: skip
    rng = sp.rng
    reach = cruise * duration + 10.0
    lane = ego.path
    manoeuvres = maneuver_scenarios.place(scene, reach, planned)
    names = [m.name for m in manoeuvres]
    met = _ahead(ego, controls, reach)
    if any(c.kind == TRAFFIC_LIGHT for c in met):
        names.append("signalised_junction")
    if any(c.kind == STOP_SIGN for c in met):
        names.append("stop_sign_junction")
    lights = [c for c in met if c.kind == TRAFFIC_LIGHT]
    if lights and rng.random() < RUNNER_P and _red_light_runner(sp, layout, lights[0]):
        names.append("red_light_runner")
    pulls_out = any(m.base is not None for m in manoeuvres)
    if (
        rng.random() < HIDDEN_PEDESTRIAN_P
        and not pulls_out
        and _hidden_pedestrian(sp, layout, ego, cruise, reach)
    ):
        names.append("pedestrian_behind_parked")
    if any(a.path is lane and a.events and a.s > ego.s for a in sp.actors[1:]):
        names.append("lead_hard_brake")
    return names, manoeuvres


def _red_light_runner(sp: Any, layout: Layout, control: StopControl) -> bool:
    """A crossroad vehicle timed to cross the junction 1-2 s into the route's green."""
    rng = sp.rng
    lanes = [
        lane
        for lane, k in zip(layout.cross_lanes, layout.cross_lane_piece, strict=True)
        if k == control.junction
    ]
    if not lanes or control.plan is None:
        return False
    lane = lanes[int(rng.integers(len(lanes)))]
    speed = float(rng.uniform(9.0, 12.0))
    arrive = control.plan.next_change(0, 3.0, GREEN) + float(rng.uniform(1.0, 2.0))
    s_centre = float(np.argmin(np.linalg.norm(lane.points - control.centre, axis=1)) * PATH_STEP)
    s0 = s_centre - speed * arrive
    if s0 < 5.0:
        return False
    sp.add(
        "vehicle.car",
        VEHICLE,
        path=lane,
        s=s0,
        speed=speed,
        desired_speed=speed,
        rank=2.0,  # everyone yields to it
        ignores_signals=True,
    )
    return True


def _hidden_pedestrian(sp: Any, layout: Layout, ego: Actor, cruise: float, reach: float) -> bool:
    """A parked vehicle on the right shoulder and a pedestrian stepping out in front of it."""
    rng = sp.rng
    path = ego.path
    if reach < 40.0:  # a short scene: the ego would never get there
        return False
    s = ego.s + float(rng.uniform(35.0, min(90.0, reach)))
    piece = path.piece[int(s / PATH_STEP)]  # type: ignore[union-attr]
    if piece < 0 or layout.pieces[piece].kind == "junction":
        return False
    xy, heading = path.pose(s)  # type: ignore[union-attr]
    crossings = np.array([c.center for c in layout.crossings]).reshape(-1, 2)
    if len(crossings) and np.linalg.norm(crossings - xy, axis=1).min() < 15.0:
        return False
    right = np.array([np.sin(heading), -np.cos(heading)])
    shoulder = layout.shoulders[0]
    k = int(np.argmin(np.linalg.norm(shoulder.points - xy, axis=1)))
    car_xy, car_yaw = shoulder.points[k], float(shoulder.heading[k])
    car = sp.add("vehicle.car", STATIC, parked=True)
    shift = car.size[0] / 2 - 0.85
    pose = car_xy + shift * right
    car.static_pose = (float(pose[0]), float(pose[1]), car_yaw)
    ahead = np.array([np.cos(car_yaw), np.sin(car_yaw)]) * (car.size[1] / 2 + 0.5)
    spine = car_xy - right * (layout.half_width - 1.1)
    start = car_xy + ahead + right * 0.4
    end = spine + ahead - right * (layout.half_width + 2.0)
    walk = resample(start + (end - start) * np.linspace(0, 1, 20)[:, None])
    trigger = cruise * float(rng.uniform(2.0, 2.6)) + 10.0
    sp.add(
        "human.pedestrian.adult",
        PEDESTRIAN,
        path=walk,
        s=120.0,  # PATH_EXTENSION: the walk's start
        desired_speed=float(rng.uniform(1.3, 1.8)),
        trigger=(start, trigger),
    )
    return True


def priority_traffic(controls: list[StopControl], actors: list[Actor]) -> dict[int, list[int]]:
    """Junction piece -> indices of the vehicles with priority there: those whose path passes
    through the junction's square without crossing one of its stop lines (the crossroad, and
    the oncoming traffic that enters from a crossroad arm), whom a stop sign yields to."""
    out: dict[int, list[int]] = {}
    for junction in sorted({c.junction for c in controls}):
        lines = [c for c in controls if c.junction == junction]
        centre, radius = lines[0].centre, lines[0].square_radius
        for i, a in enumerate(actors[1:], start=1):
            if a.kind != VEHICLE or a.path is None:
                continue
            if np.linalg.norm(a.path.points - centre, axis=1).min() > radius:
                continue
            if all(line_crossing(a.path, c) is None for c in lines):
                out.setdefault(junction, []).append(i)
    return out


def sample_scenario(
    controls: list[StopControl],
    time: float,
    causes: list[str],
    line: tuple[int, bool],
    lead: tuple[str, float, float] | None = None,
) -> SampleScenario:
    """The per-keyframe record: the causes binding the ego over the next 3 s, the light states,
    the next stop line on the route with what it demands, and the ego's lead (``SampleScenario``)."""
    tags = sorted({c for c in causes if c in CAMERA_TAGS})
    ability = next((ABILITY_OF_TAG[t] for t in ABILITY_OF_TAG if t in tags), "")
    lights = {c.token: c.state(time) for c in controls if c.kind == TRAFFIC_LIGHT}
    index, demanded = line
    stop_line, rule = None, STOP_RULE_NAMES[0]
    if index >= 0:
        control = controls[index]
        stop_line = control.points.copy()
        if demanded:
            kind = STOP_RULE_STOP_SIGN if control.kind == STOP_SIGN else STOP_RULE_RED_LIGHT
            rule = STOP_RULE_NAMES[kind]
    return SampleScenario(ability, tags, lights, stop_line, rule, lead)
