"""A scene of the synthetic world at its first instant: road, controls, actors, their simulation.

:func:`build_scene` picks a road type (lanes, cruise speed), lays out a route (``roads``) with its
junction controls, populates it (``population``), places the catalogue's scenarios and
manoeuvres and hands every actor to one :class:`~datamodules.synthetic.agents.Simulation` that
steps them at ``SIM_HZ``. The ego's future depends on what is ahead of it: lead cars that brake
or stop, pedestrians that step onto zebra crossings (or the road) as the ego approaches, cross
traffic in junctions, and curves and turns that need slowing, so its own speed and command alone
do not predict it. :func:`agent_state` turns an actor's state into its annotation.
``np.random.default_rng([seed, index])`` drives everything: the same seed gives the same scene.
``recording`` runs a scene into its :class:`~datamodules.synthetic.scene_types.SceneLog`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.spec import EGO_LENGTH, EGO_WIDTH, KEYFRAME_HZ, SAMPLES_PER_SCENE
from datamodules.synthetic import maneuver_scenarios, scenarios
from datamodules.synthetic.agents import PEDESTRIAN, VEHICLE, Actor, ActorState, Simulation
from datamodules.synthetic.placement import Placement
from datamodules.synthetic.population import Spawner, populate
from datamodules.synthetic.roads import PATH_EXTENSION, Layout, build_layout
from datamodules.synthetic.scene_types import AgentState, MapGeometry
from datamodules.synthetic.traffic_control import StopControl, junction_controls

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
RENDER_STREAM = 1  # keeps the renderer's random stream apart from the world's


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

    def map_geometry(self) -> MapGeometry:
        """The scene's map with its stop lines, as the renderer draws it and the writer stores it."""
        self.layout.map.stop_lines = [c.geometry() for c in self.controls]
        return self.layout.map


def render_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream of scene ``index``'s images (ground texture, lighting), apart from the
    world's ``default_rng([seed, index])``: a dataroot's images and the closed loop's agree."""
    return np.random.default_rng([seed, index, RENDER_STREAM])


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
    sp = Spawner(rng, name)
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
    scenarios.stage_red_wait(controls, ego, cruise, duration, rng)
    populate(sp, layout, ego, cruise, duration)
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
