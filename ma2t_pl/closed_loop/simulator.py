"""The closed loop on the synthetic world: a policy drives the ego, the world reacts, Bench2Drive
scores it.

A route (:class:`~ma2t_pl.closed_loop.routes.RouteSpec`) is a scene of the world
(``datamodules.synthetic.world.build_scene(seed, index, samples)``) and the stretch of the ego's
lane that the world's own expert drives in the route's duration
(:mod:`~ma2t_pl.closed_loop.route_setup`). :class:`ClosedLoop` runs it:

* every ``CONTROL_DT`` = 0.05 s (Bench2Drive's 20 Hz, which the controller's gains assume) the
  last plan, fixed in the world since it was made, is seen from the car's current lidar frame
  (``frames.replan_frame``), Bench2Drive's PID controller turns it and the route's next node into
  steer, throttle and brake, the world steps every other road user by its own rules (IDM, stop
  rules, yielding, the scenario scripts; ``agents.Simulation`` with the ego set from outside,
  :meth:`~datamodules.synthetic.agents.Simulation.set_ego`), and the kinematic bicycle moves the
  ego;
* every ``PLAN_EVERY`` steps (the keyframe rate, 2 Hz) the policy gets an observation
  (:mod:`~ma2t_pl.closed_loop.sensing`): a batch in the project's layout
  (``datamodules/spec.py``): the six cameras rendered by the data's renderer from the ego's
  simulated pose (and passed through the data's JPEG encoding), ``lidar2img`` and the other
  camera matrices as the reader builds them, the CAN-bus status of the simulated ego, the command
  from the route ahead by UniAD's rule and, for temporal policies, the previous keyframes of this
  very run; it returns six waypoints in the lidar frame, 0.5 s apart;
* after every step the criteria run: collisions (box overlap, ``datamodules.synthetic.collisions``,
  counted by :class:`~ma2t_pl.closed_loop.collisions.CollisionFilter`), red lights and stop signs
  (:mod:`~ma2t_pl.closed_loop.rules`), route completion and the distance outside the route's lanes
  (:mod:`~ma2t_pl.closed_loop.progress`), and the time limit, a blocked car and a deviation
  (:mod:`~ma2t_pl.closed_loop.termination`).

Everything is numpy and seeded by the route: the same route and policy give the same result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from datamodules.nuscenes_reader import pose_matrix
from datamodules.spec import DEFAULT_IMAGE_SIZE, KEYFRAME_HZ, PLAN_STEPS
from datamodules.synthetic.agents import PEDESTRIAN, STATIC, Simulation
from datamodules.synthetic.collisions import box_corners, overlaps
from datamodules.synthetic.render import Renderer
from datamodules.synthetic.rig import lidar_calibration
from datamodules.synthetic.roads import LANE_WIDTH
from ma2t_pl.closed_loop import vehicle
from ma2t_pl.closed_loop.collisions import CollisionFilter
from ma2t_pl.closed_loop.controller import PIDController
from ma2t_pl.closed_loop.frames import Pose, lidar_to_world, replan_frame, world_to_lidar
from ma2t_pl.closed_loop.progress import RouteProgress
from ma2t_pl.closed_loop.route_planner import TargetPointPlanner
from ma2t_pl.closed_loop.route_setup import PathProjector, Route, build_route, fork, in_squares
from ma2t_pl.closed_loop.rules import RedLightTest, StopSignTest
from ma2t_pl.closed_loop.scoring import Infraction, InfractionKind, RouteResult
from ma2t_pl.closed_loop.sensing import EgoSensors, Observation
from ma2t_pl.closed_loop.termination import OFFROAD_MAX_M, BlockedTest, RouteTimeout
from ma2t_pl.closed_loop.vehicle import VehicleState

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.policies import Policy
    from ma2t_pl.closed_loop.routes import RouteSpec

CONTROL_DT = 0.05  # s: Bench2Drive's step (20 Hz)
PLAN_EVERY = round(1.0 / KEYFRAME_HZ / CONTROL_DT)  # control steps per keyframe (10)
CONTACT_RANGE_M = 20.0  # centres farther apart than this cannot touch
COLLISION_MARGIN_M = 0.0  # any overlap is a contact, as CARLA's collision sensor


def actor_kind(sim: Simulation, i: int) -> str:
    """The collision kind of actor ``i``: pedestrians, moving vehicles, and static objects.

    Parked vehicles, cones and barriers are ``static``: Bench2Drive's parked cars are static
    meshes (``static.prop.mesh``), whose collisions it counts as ``collisions_layout``.
    """
    if sim.kind[i] == PEDESTRIAN:
        return "pedestrian"
    return "static" if sim.kind[i] == STATIC else "vehicle"


@dataclass
class KeyframeRecord:
    """One keyframe of a run, for the animation."""

    time: float
    centre: np.ndarray
    yaw: float
    speed: float
    plan_world: np.ndarray  # [6, 2]
    actors: np.ndarray  # [M, 6] x, y, yaw, width, length, kind (0 vehicle, 1 walker, 2 static)
    lights: list[tuple[np.ndarray, str]]  # stop lines: points [2, 2] and what they show
    infractions: list[str]
    front: np.ndarray | None  # uint8 [H, W, 3]


@dataclass
class RunOutput:
    result: RouteResult
    keyframes: list[KeyframeRecord] = field(default_factory=list)


class ClosedLoop(EgoSensors):
    """One run of one route by one policy; :meth:`run` drives it to its end."""

    def __init__(
        self,
        route: Route,
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        jpeg: bool = True,
    ) -> None:
        self.route = route
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.jpeg = jpeg
        self.sim = fork(route.setup.simulation)
        self.time = 0.0
        ego = route.setup.actors[0]
        st = self.sim.state()
        self.ego = VehicleState.from_centre(st.xy[0], float(st.yaw[0]), float(ego.speed))
        self.projector = PathProjector(route.ego_path.points, route.s_start)
        self._renderer: Renderer | None = None
        self._lidar = pose_matrix(lidar_calibration().translation, lidar_calibration().rotation)
        self.sim.set_ego(st.xy[0], float(st.yaw[0]), self.ego.speed, route.s_start)
        self._history: list[tuple[int, dict[str, np.ndarray]]] = []
        self.history_frames = 0

    def outside_lanes(self, centre: np.ndarray, lateral: float) -> bool:
        """Outside the route's lanes: off every lane of the route's direction (the shoulder,
        the oncoming lanes, off the road); never inside a junction square, where Bench2Drive's
        ``OutsideRouteLanesTest`` does not check the lane either."""
        if in_squares(centre, self.route.squares):
            return False
        offset = self.route.lane_offset + lateral  # right of the road's centre line
        return not 0.0 <= offset <= self.route.setup.lanes * LANE_WIDTH

    def contacts(self) -> list[tuple[str, str]]:
        """``(actor id, kind)`` of every road user the ego's box overlaps now."""
        st = self.sim.state()
        near = np.flatnonzero(np.linalg.norm(st.xy - st.xy[0], axis=1) < CONTACT_RANGE_M)
        near = near[near > 0]
        if len(near) == 0:
            return []
        size = self.sim.size
        ego = box_corners(st.xy[:1], st.yaw[:1], size[:1, 0], size[:1, 1])[0]
        others = box_corners(st.xy[near], st.yaw[near], size[near, 0], size[near, 1])
        hit = near[overlaps(ego, others, COLLISION_MARGIN_M)]
        actors = self.route.setup.actors
        return [(actors[i].instance_id, actor_kind(self.sim, int(i))) for i in hit]

    def run(self, policy: Policy, record: bool = False) -> RunOutput:
        """Drive the route with ``policy`` to its end; ``record`` keeps every keyframe (with the
        front camera) for an animation."""
        route = self.route
        self.history_frames = int(policy.history)
        controller = PIDController()
        targets = TargetPointPlanner(route.nodes)
        progress = RouteProgress(route.points)
        collisions = CollisionFilter()
        red = RedLightTest(route.setup.controls)
        stop = StopSignTest(route.setup.controls)
        timeout = RouteTimeout(route.points, route.speed_limit)
        blocked = BlockedTest()
        half_length = float(self.sim.size[0, 1]) / 2
        infractions: list[Infraction] = []
        records: list[KeyframeRecord] = []
        policy.start(self)
        plan = planned_at = None
        step = 0
        end: InfractionKind | None = None
        while True:
            if step % PLAN_EVERY == 0:
                obs = self.observe(step // PLAN_EVERY, policy)
                plan = np.asarray(policy.plan(obs), dtype=np.float64).reshape(PLAN_STEPS, 2)
                if not np.all(np.isfinite(plan)):
                    raise ValueError(f"policy {policy.name} returned a non-finite plan")
                planned_at = obs.lidar_pose
                if record:
                    records.append(self._record(plan, planned_at, infractions, obs))
            now = self.lidar_pose()
            local = replan_frame(plan, planned_at, now)
            target = world_to_lidar(targets.step(np.array([self.ego.x, self.ego.y]))[None], now)
            control = controller.step(local, self.ego.speed, target[0])
            st = self.sim.state()
            self.sim.step(CONTROL_DT, st.xy[0])  # the others react to the ego as it is now
            self.ego = vehicle.step(
                self.ego, control.steer, control.throttle, control.brake, CONTROL_DT
            )
            self.time = round((step + 1) * CONTROL_DT, 6)
            step += 1
            centre = self.ego.centre()
            s, lateral = self.projector.project(centre)
            self.sim.set_ego(centre, self.ego.yaw, self.ego.speed, s, self.ego.accel)
            # the criteria, on the state after the step
            pos = (float(centre[0]), float(centre[1]))
            infractions += collisions.step(self.time, centre, self.ego.speed, self.contacts())
            infractions += red.step(self.time, centre, self.ego.yaw, half_length)
            infractions += stop.step(self.time, centre, self.ego.yaw, self.ego.speed)
            progress.update(centre, self.outside_lanes(centre, lateral))
            if progress.reached_goal:
                break
            if abs(lateral) > OFFROAD_MAX_M:
                end = InfractionKind.ROUTE_DEVIATION
            elif blocked.update(self.time, self.ego.speed):
                end = InfractionKind.VEHICLE_BLOCKED
            elif timeout.update(self.time, centre):
                end = InfractionKind.ROUTE_TIMEOUT
            if end is not None:
                infractions.append(Infraction(end, self.time, pos))
                break
        if record:
            records.append(self._record(plan, planned_at, infractions, None))
        result = RouteResult(
            route_id=route.spec.route_id,
            abilities=route.spec.abilities,
            length_m=route.length_m,
            completion=progress.completion,
            infractions=tuple(infractions),
            outside_route_percent=round(progress.outside_percent, 6),
            outside_route_m=round(progress.outside_m, 6),
            first_junction_m=route.first_junction_m,
            scenario=", ".join(route.setup.scenarios),
            duration_s=self.time,
            extra={
                "seed": route.spec.seed,
                "index": route.spec.index,
                "policy": policy.name,
                "time_limit_s": round(timeout.limit, 6),
            },
        )
        return RunOutput(result, records)

    def _record(
        self,
        plan: np.ndarray,
        planned_at: Pose,
        infractions: list[Infraction],
        obs: Observation | None,
    ) -> KeyframeRecord:
        st = self.sim.state()
        near = np.flatnonzero(np.linalg.norm(st.xy - st.xy[0], axis=1) < 70.0)
        near = near[near > 0]
        size = self.sim.size
        actors = np.stack(
            [st.xy[near, 0], st.xy[near, 1], st.yaw[near], size[near, 0], size[near, 1]]
            + [self.sim.kind[near].astype(np.float64)],
            axis=1,
        )
        lights = [
            (c.points.copy(), c.state(self.time) if c.plan else "stop")
            for c in self.route.setup.controls
        ]
        images = None
        if obs is not None:
            images = obs.attacked_img if obs.attacked_img is not None else obs.batch.get("img")
        if images is not None:
            front = (images[0, 0].transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)
        else:
            front = self.renderer.render(self.frame())["CAM_FRONT"]
        return KeyframeRecord(
            time=self.time,
            centre=self.ego.centre(),
            yaw=self.ego.yaw,
            speed=self.ego.speed,
            plan_world=lidar_to_world(plan, planned_at),
            actors=actors,
            lights=lights,
            infractions=[f"{i.kind.value} at {i.time:.1f} s" for i in infractions],
            front=front,
        )


def run_route(spec: RouteSpec, policy: Policy, record: bool = False, **kwargs: Any) -> RunOutput:
    """Build and drive one route (the worker's unit of work)."""
    return ClosedLoop(build_route(spec), **kwargs).run(policy, record=record)
