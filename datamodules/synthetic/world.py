"""The synthetic driving world: one seeded 20 s scene -> a :class:`SceneLog` (no images yet).

A scene picks a road type (lanes, cruise speed), lays out a route (``roads``), populates it with
nuScenes classes at their mean sizes and simulates them at 10 Hz (``agents``), recording every
0.5 s. The ego's future depends on what is ahead of it: lead cars that brake or stop, pedestrians
that step onto zebra crossings (or the road) as the ego approaches, cross traffic in junctions,
and curves and turns that need slowing, so its own speed and command alone do not predict it.
``np.random.default_rng([seed, index])`` drives everything: the same seed gives the same scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.spec import EGO_LENGTH, EGO_WIDTH, KEYFRAME_HZ, PLAN_STEPS, SAMPLES_PER_SCENE
from datamodules.synthetic import maneuver_scenarios, scenarios
from datamodules.synthetic.agents import PEDESTRIAN, STATIC, VEHICLE, Actor, ActorState, Simulation
from datamodules.synthetic.collisions import box_corners, overlaps
from datamodules.synthetic.placement import Placement
from datamodules.synthetic.roads import (
    PATH_EXTENSION,
    PATH_STEP,
    Layout,
    Path,
    build_layout,
    resample,
)
from datamodules.synthetic.scene_types import AgentState, CanPose, Frame, SceneLog
from datamodules.synthetic.traffic_control import StopControl, junction_controls, props_at

# nuScenes mean box sizes (width, length, height), metres.
MEAN_SIZES: dict[str, tuple[float, float, float]] = {
    "vehicle.car": (1.95, 4.62, 1.73),
    "vehicle.truck": (2.5, 6.9, 2.8),
    "vehicle.bus.rigid": (2.95, 11.2, 3.5),
    "vehicle.trailer": (2.9, 12.3, 3.9),
    "vehicle.construction": (2.8, 6.4, 3.2),
    "human.pedestrian.adult": (0.67, 0.73, 1.77),
    "vehicle.motorcycle": (0.77, 2.1, 1.46),
    "vehicle.bicycle": (0.6, 1.7, 1.28),
    "movable_object.trafficcone": (0.41, 0.41, 1.07),
    "movable_object.barrier": (2.53, 0.5, 0.98),
}
# road type -> (lanes per direction, cruise speed range m/s)
ROAD_TYPES: dict[str, tuple[int, tuple[float, float]]] = {
    "residential": (1, (6.0, 8.5)),
    "urban": (2, (8.5, 11.5)),
    "arterial": (2, (11.5, 14.0)),
}
SIM_HZ = 10
ANNOTATION_RADIUS = 55.0  # metres around the ego within which objects are annotated
EGO_REAR_AXLE = 1.3  # box centre ahead of the ego frame origin (rear axle), metres
EGO_HEIGHT = 1.56
TIMESTAMP_ORIGIN_US = 1_533_000_000_000_000


def _size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    w, length, h = MEAN_SIZES[category]
    k = rng.uniform(0.92, 1.08, size=3)
    return (float(w * k[0]), float(length * k[1]), float(h * k[2]))


def _moving_vehicle_category(rng: np.random.Generator) -> str:
    names = ["vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.motorcycle"]
    return str(rng.choice(names, p=[0.8, 0.09, 0.05, 0.06]))


def _project(path: Path, xy: np.ndarray) -> float:
    return float(np.argmin(np.linalg.norm(path.points - xy, axis=1)) * PATH_STEP)


def _reversed(path: Path) -> Path:
    return Path(path.points[::-1].copy(), path.heading[::-1] + np.pi, path.piece[::-1].copy())


class _Spawner:
    """Collects the actors of one scene; ids are numbered in spawn order."""

    def __init__(self, rng: np.random.Generator, name: str) -> None:
        self.rng, self.name, self.actors = rng, name, []
        self.serial = 0  # the next id's number: never reused, though a scenario removes actors

    def add(self, category: str, kind: int, **kwargs: object) -> Actor:
        self.serial = max(self.serial, len(self.actors)) + 1  # the ego, appended directly, is 0
        actor = Actor(
            f"{self.name}/{self.serial - 1:03d}",
            category,
            _size(self.rng, category),
            kind,
            **kwargs,  # type: ignore[arg-type]
        )
        self.actors.append(actor)
        return actor

    def vehicle(
        self,
        category: str,
        path: Path,
        s: float,
        speed: float,
        desired_speed: float,
        events: list[tuple[float, float, float]] | None = None,
        rank: float | None = None,
    ) -> Actor:
        """A moving vehicle on ``path``; its crossing ``rank`` random unless given."""
        return self.add(
            category,
            VEHICLE,
            path=path,
            s=s,
            speed=speed,
            desired_speed=desired_speed,
            rank=float(self.rng.uniform(0.01, 1.0)) if rank is None else rank,
            events=events or [],
        )

    def brake_events(self, duration: float, p: float) -> list[tuple[float, float, float]]:
        """Maybe one stop or strong slow-down, at a random time in the scene."""
        if self.rng.random() > p:
            return []
        t0 = float(self.rng.uniform(1.5, max(2.0, duration - 5.0)))
        factor = float(self.rng.choice([0.0, 0.0, 0.35]))
        return [(t0, t0 + float(self.rng.uniform(2.0, 5.0)), factor)]


def _populate(sp: _Spawner, lay: Layout, ego: Actor, cruise: float, duration: float) -> None:
    rng = sp.rng
    span = (ego.s - 35.0, ego.s + cruise * duration + 40.0)
    ego_path: Path = ego.path  # type: ignore[assignment]

    def route_xy(s: float) -> np.ndarray:
        return ego_path.pose(s)[0]

    def vehicle(path: Path, s: float, v0: float, events_p: float) -> None:
        speed = v0 * float(rng.uniform(0.6, 1.0))
        category = _moving_vehicle_category(rng)
        rank = float(rng.uniform(0.01, 1.0))  # drawn before the events: scenes stay the same
        sp.vehicle(category, path, s, speed, v0, sp.brake_events(duration, events_p), rank)

    # ego lane: up to two leads (often braking) and a follower
    ahead = ego.s
    for _ in range(int(rng.choice([0, 1, 1, 2]))):
        ahead += float(rng.uniform(14.0, 32.0))
        vehicle(ego_path, ahead, cruise * float(rng.uniform(0.7, 1.0)), 0.7)
    if rng.random() < 0.6:
        vehicle(ego_path, ego.s - float(rng.uniform(10.0, 25.0)), cruise, 0.2)
    # other same-direction lanes, then oncoming traffic along the whole stretch the ego covers
    for lane in lay.forward_lanes:
        if lane is ego_path:
            continue
        s = _project(lane, route_xy(span[0])) + float(rng.uniform(0, 15))
        while s < _project(lane, route_xy(span[1])):
            vehicle(lane, s, cruise * float(rng.uniform(0.8, 1.15)), 0.3)
            s += float(rng.uniform(14.0, 40.0))
    for lane in lay.backward_lanes:
        s_end = _project(lane, route_xy(span[0] - 10.0))
        s = _project(lane, route_xy(span[1] + cruise * duration)) + float(rng.uniform(0, 20))
        while s < s_end:
            vehicle(lane, s, cruise * float(rng.uniform(0.8, 1.1)), 0.15)
            s += float(rng.uniform(22.0, 55.0))
    # crossroad traffic near the route
    route = ego_path.pose(np.arange(span[0], span[1], 5.0))[0]
    for lane in lay.cross_lanes:
        mid = lane.points[len(lane.points) // 2]
        if np.linalg.norm(route - mid, axis=1).min() < 30.0 and rng.random() < 0.45:
            s = PATH_EXTENSION + float(rng.uniform(0.0, 30.0))
            vehicle(lane, s, float(rng.uniform(6.0, 10.0)), 0.0)
    _populate_roadside(sp, lay, span, route_xy, duration)
    _populate_pedestrians(sp, lay, ego, span, route_xy, cruise)


def _park(sp: _Spawner, category: str, shoulder_xy: np.ndarray, yaw: float) -> None:
    """A parked vehicle on the shoulder, pushed outwards so its inner side clears the lane."""
    actor = sp.add(category, STATIC, parked=True)
    shift = actor.size[0] / 2 - 0.85  # the shoulder path runs 1.1 m outside the outer lane
    xy = shoulder_xy + shift * np.array([np.sin(yaw), -np.cos(yaw)])
    actor.static_pose = (float(xy[0]), float(xy[1]), yaw)


def _populate_roadside(sp: _Spawner, lay: Layout, span, route_xy, duration: float) -> None:
    """Parked vehicles, a construction site with cones and barriers, cyclists on the shoulder."""
    rng = sp.rng
    crossing_xy = np.array([c.center for c in lay.crossings]).reshape(-1, 2)
    for shoulder in lay.shoulders:
        s, s_end = sorted(
            (_project(shoulder, route_xy(span[0])), _project(shoulder, route_xy(span[1])))
        )
        while s < s_end:
            s += float(rng.uniform(7.0, 25.0))
            xy, yaw = shoulder.pose(s)
            piece = lay.pieces[shoulder.piece[int(s / PATH_STEP)]]
            near_crossing = len(crossing_xy) and np.linalg.norm(crossing_xy - xy, axis=1).min() < 8
            if piece.kind == "junction" or near_crossing or rng.random() > 0.45:
                continue
            category = str(
                rng.choice(
                    [
                        "vehicle.car",
                        "vehicle.truck",
                        "vehicle.trailer",
                        "vehicle.construction",
                        "vehicle.bicycle",
                    ],
                    p=[0.8, 0.07, 0.05, 0.03, 0.05],
                )
            )
            _park(sp, category, xy, float(yaw))
    right = lay.shoulders[0]
    if rng.random() < 0.4:  # construction site on the right shoulder
        s0 = _project(right, route_xy(float(rng.uniform(span[0] + 30.0, span[1]))))
        for k in range(int(rng.integers(4, 8))):
            xy, yaw = right.pose(s0 + 4.0 * k)
            sp.add("movable_object.trafficcone", STATIC, static_pose=(xy[0], xy[1], float(yaw)))
        for k in range(int(rng.integers(2, 5))):
            xy, yaw = right.pose(s0 + 2.0 + 4.0 * k)
            normal = np.array([np.sin(yaw), -np.cos(yaw)])
            pose = xy + 1.2 * normal
            sp.add("movable_object.barrier", STATIC, static_pose=(pose[0], pose[1], float(yaw)))
        xy, yaw = right.pose(s0 + 32.0)
        _park(sp, "vehicle.construction", xy, float(yaw))
    if rng.random() < 0.4:
        s = _project(right, route_xy(span[0] + float(rng.uniform(20.0, 60.0))))
        sp.add(
            str(rng.choice(["vehicle.bicycle", "vehicle.motorcycle"], p=[0.8, 0.2])),
            VEHICLE,
            path=right,
            s=s,
            speed=4.5,
            desired_speed=float(rng.uniform(3.5, 6.0)),
            rank=1.0,
        )


def _crossing_walker(
    sp: _Spawner, centre: np.ndarray, heading: float, half: float, trigger: float
) -> None:
    rng = sp.rng
    normal = np.array([-np.sin(heading), np.cos(heading)]) * rng.choice([-1.0, 1.0])
    along = np.array([np.cos(heading), np.sin(heading)]) * float(rng.uniform(-1.3, 1.3))
    a, b = centre + along - normal * (half + 1.5), centre + along + normal * (half + 1.5)
    path = resample(a + (b - a) * np.linspace(0, 1, 20)[:, None])
    sp.add(
        "human.pedestrian.adult",
        PEDESTRIAN,
        path=path,
        s=PATH_EXTENSION + float(rng.uniform(0.0, 0.8)),
        desired_speed=float(rng.uniform(1.1, 1.7)),
        trigger=(centre, trigger),
    )


def _populate_pedestrians(
    sp: _Spawner, lay: Layout, ego: Actor, span, route_xy, cruise: float
) -> None:
    rng = sp.rng
    route = ego.path.pose(np.arange(span[0], span[1], 5.0))[0]  # type: ignore[union-attr]
    for c in lay.crossings:
        if np.linalg.norm(route - c.center, axis=1).min() > 20.0 or rng.random() > 0.75:
            continue
        trigger = float(rng.uniform(15.0, 25.0) + 1.5 * cruise)
        for _ in range(int(rng.integers(1, 4))):
            _crossing_walker(sp, c.center, c.road_heading, c.half_length, trigger)
    if rng.random() < 0.3:  # someone crossing away from a zebra
        s = float(rng.uniform(ego.s + 40.0, span[1]))
        xy, heading = ego.path.pose(s)  # type: ignore[union-attr]
        _crossing_walker(sp, xy, float(heading), lay.half_width * 2, float(rng.uniform(20.0, 35.0)))
    for side in lay.sidewalks:
        s, s_end = sorted((_project(side, route_xy(span[0])), _project(side, route_xy(span[1]))))
        while s < s_end:
            s += float(rng.uniform(8.0, 30.0))
            path = side if rng.random() < 0.5 else _reversed(side)
            s_here = s if path is side else path.length - s
            standing = rng.random() < 0.2
            sp.add(
                "human.pedestrian.adult",
                PEDESTRIAN,
                path=path,
                s=s_here,
                desired_speed=0.0 if standing else float(rng.uniform(0.9, 1.6)),
            )


def _attribute(actor: Actor, speed: float) -> str:
    if actor.category.startswith("movable_object"):
        return ""
    if actor.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.without_rider" if actor.parked else "cycle.with_rider"
    if actor.kind == PEDESTRIAN:
        return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    if actor.parked:
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0.3 else "vehicle.stopped"


def agent_state(
    actor: Actor, st: ActorState, i: int, brake_lights: bool, distance: float
) -> AgentState:
    """Actor ``i`` of state ``st`` as an annotation; ``distance`` to the ego sets its
    visibility."""
    h = actor.size[2]
    speed = float(st.speed[i])
    yaw = float(st.yaw[i])
    return AgentState(
        instance_id=actor.instance_id,
        category=actor.category,
        size=actor.size,
        center=(float(st.xy[i, 0]), float(st.xy[i, 1]), h / 2),
        yaw=yaw,
        velocity=(speed * float(np.cos(yaw)), speed * float(np.sin(yaw))),
        attribute=_attribute(actor, speed),
        visibility="4" if distance < 30 else ("3" if distance < 45 else "2"),
        brake_lights=brake_lights,
    )


def scene_name(seed: int, index: int) -> str:
    return f"synth-{seed}-{index:04d}"


@dataclass
class SceneSetup:
    """A scene before it runs: its road, its actors (the ego first) and their simulation."""

    name: str
    road_type: str
    lanes: int
    layout: Layout
    actors: list[Actor]
    simulation: Simulation
    controls: list[StopControl]
    scenarios: list[str]  # the catalogue's scenario names placed in the scene


def build_scene(seed: int, index: int, samples_per_scene: int = SAMPLES_PER_SCENE) -> SceneSetup:
    """Scene ``index`` of the dataset with ``seed`` at its first instant (all random draws)."""
    if samples_per_scene < 1:
        raise ValueError(f"samples_per_scene must be >= 1, got {samples_per_scene}")
    rng = np.random.default_rng([seed, index])
    name = scene_name(seed, index)
    road_type = str(rng.choice(list(ROAD_TYPES)))
    lanes, (v_lo, v_hi) = ROAD_TYPES[road_type]
    cruise = float(rng.uniform(v_lo, v_hi))
    duration = samples_per_scene / KEYFRAME_HZ
    planned = maneuver_scenarios.plan(rng)
    layout = build_layout(
        rng,
        lanes,
        route_length=cruise * duration + 160.0,
        junction_p=scenarios.JUNCTION_P,
        first_line=planned.first_straight(scenarios.FIRST_STRAIGHT),
    )
    controls = junction_controls(layout, rng)
    ego_lane = 0 if planned.parking_exit else int(rng.integers(0, lanes))
    ego_path = layout.forward_lanes[ego_lane]
    sp = _Spawner(rng, name)
    start_speed = 0.0 if rng.random() < 0.1 else cruise * float(rng.uniform(0.5, 1.0))
    ego = Actor(
        f"{name}/ego",
        "vehicle.car",
        (EGO_WIDTH, EGO_LENGTH, EGO_HEIGHT),
        VEHICLE,
        path=ego_path,
        s=PATH_EXTENSION + 15.0,
        speed=start_speed,
        desired_speed=cruise,
        rank=0.0,
    )
    sp.actors.append(ego)
    _populate(sp, layout, ego, cruise, duration)
    scene = Placement(sp, layout, controls, ego, cruise)
    placed, manoeuvres = scenarios.place(scene, duration, planned)
    priority = scenarios.priority_traffic(controls, sp.actors)
    gates = maneuver_scenarios.gates(manoeuvres, sp.actors)
    sim = Simulation(sp.actors, controls, priority, gates)
    return SceneSetup(name, road_type, lanes, layout, sp.actors, sim, controls, placed)


def ego_frame_origin(state: ActorState) -> np.ndarray:
    """The ego frame's origin (rear axle) in world x, y: what ``ego_pose`` records."""
    yaw = float(state.yaw[0])
    return state.xy[0] - EGO_REAR_AXLE * np.array([np.cos(yaw), np.sin(yaw)])


def generate_scene(seed: int, index: int, samples_per_scene: int = SAMPLES_PER_SCENE) -> SceneLog:
    """Scene ``index`` of the dataset with ``seed``: roads, traffic, ego route, 2 Hz keyframes."""
    setup = build_scene(seed, index, samples_per_scene)
    name, layout, sim = setup.name, setup.layout, setup.simulation

    steps_per_sample = round(SIM_HZ / KEYFRAME_HZ)
    states, ego_track, lamps, causes, lines = [], [], [], [], []
    horizon = PLAN_STEPS * steps_per_sample  # the causes of the next 3 s label a keyframe
    for step in range((samples_per_scene - 1) * steps_per_sample + horizon):
        st = sim.state()
        if step % steps_per_sample == 0 and len(states) < samples_per_scene:
            states.append(st)
            lamps.append(sim.brake_lights())
            lines.append(sim.ego_line())
        if step < samples_per_scene * steps_per_sample:
            ego_track.append(st)
        sim.step(1.0 / SIM_HZ, st.xy[0])
        causes.append(sim.ego_cause)
        if step + 1 == samples_per_scene * steps_per_sample:
            ego_track.append(sim.state())  # one more for the rates of the last message

    dist = np.stack([np.linalg.norm(st.xy - st.xy[0], axis=1) for st in states])  # [T, N]
    near = dist < ANNOTATION_RADIUS
    frames = []
    t0 = TIMESTAMP_ORIGIN_US + index * 60_000_000
    for t, st in enumerate(states):
        yaw = float(st.yaw[0])
        origin = ego_frame_origin(st)
        agents = []
        for i, actor in enumerate(setup.actors[1:], start=1):
            seen = np.flatnonzero(near[:, i])
            if len(seen) == 0 or not (seen[0] <= t <= seen[-1]):
                continue  # annotated over one contiguous stretch of frames
            agents.append(agent_state(actor, st, i, bool(lamps[t][i]), float(dist[t, i])))
        time = t / KEYFRAME_HZ
        window = causes[t * steps_per_sample : t * steps_per_sample + horizon]
        frames.append(
            Frame(
                timestamp_us=t0 + round(t * 1e6 / KEYFRAME_HZ),
                ego_translation=(float(origin[0]), float(origin[1]), 0.0),
                ego_yaw=yaw,
                agents=agents,
                props=props_at(setup.controls, time),
                scenario=scenarios.sample_scenario(setup.controls, time, window, lines[t]),
            )
        )
    layout.map.stop_lines = [c.geometry() for c in setup.controls]
    turns = sum(p.kind == "junction" and p.turn != 0 for p in layout.pieces)
    description = (
        f"{setup.road_type} road, {setup.lanes} lane(s) per direction, "
        f"{turns} junction turns on the route; scenarios: "
        + (", ".join(setup.scenarios) if setup.scenarios else "none")
    )
    return SceneLog(
        name,
        name,
        description,
        frames,
        layout.map,
        can_bus(ego_track, t0),
        setup.scenarios,
    )


def can_bus(track: list[ActorState], t0_us: int) -> list[CanPose]:
    """The ego's CAN bus pose messages at the simulation rate, one per state but the last.

    Speed is the simulated one; acceleration and yaw rate are what the vehicle does over the
    next simulation step (what an IMU reads at that instant; the planning horizon starts 0.5 s
    later), the lateral acceleration ``speed * yaw rate``. Positions are the ego frame's origin,
    as in ``ego_pose``.
    """
    dt = 1.0 / SIM_HZ
    messages = []
    for k, (now, nxt) in enumerate(zip(track[:-1], track[1:], strict=True)):
        yaw, speed = float(now.yaw[0]), float(now.speed[0])
        yaw_rate = float(np.arctan2(np.sin(nxt.yaw[0] - yaw), np.cos(nxt.yaw[0] - yaw))) / dt
        origin = ego_frame_origin(now)
        messages.append(
            CanPose(
                utime=t0_us + round(k * 1e6 * dt),
                translation=(float(origin[0]), float(origin[1]), 0.0),
                yaw=yaw,
                velocity=(speed, 0.0, 0.0),
                acceleration=((float(nxt.speed[0]) - speed) / dt, speed * yaw_rate, 0.0),
                rotation_rate=(0.0, 0.0, yaw_rate),
            )
        )
    return messages


def expert_collisions(
    setup: SceneSetup, steps: int, margin: float = 0.05
) -> list[tuple[float, str]]:
    """Run ``setup`` for ``steps`` simulation steps; every (time, instance id) at which the
    ego's box overlaps another road user's by more than ``margin`` metres."""
    sim, actors = setup.simulation, setup.actors
    size = np.array([a.size for a in actors])
    hits = []
    for _ in range(steps):
        st = sim.state()
        corners = box_corners(st.xy, st.yaw, size[:, 0], size[:, 1])
        for j in np.flatnonzero(overlaps(corners[0], corners[1:], margin)) + 1:
            hits.append((round(sim.time, 2), actors[j].instance_id))
        sim.step(1.0 / SIM_HZ, st.xy[0])
    return hits
