"""The closed loop on the synthetic world: a policy drives the ego, the world reacts, Bench2Drive
scores it.

A route (:class:`~ma2t_pl.closed_loop.routes.RouteSpec`) is a scene of the world
(``datamodules.synthetic.world.build_scene(seed, index, samples)``) and the stretch of the ego's
lane that the world's own expert drives in the route's duration. :class:`ClosedLoop` runs it:

* every ``CONTROL_DT`` = 0.05 s (Bench2Drive's 20 Hz, which the controller's gains assume) the
  last plan, fixed in the world since it was made, is seen from the car's current lidar frame
  (``frames.replan_frame``), Bench2Drive's PID controller turns it and the route's next node into
  steer, throttle and brake, the world steps every other road user by its own rules (IDM, stop
  rules, yielding, the scenario scripts; ``agents.Simulation`` with the ego set from outside,
  :meth:`~datamodules.synthetic.agents.Simulation.set_ego`), and the kinematic bicycle moves the
  ego;
* every ``PLAN_EVERY`` steps (the keyframe rate, 2 Hz) the policy gets an observation: a batch in
  the project's layout (``datamodules/spec.py``): the six cameras rendered by the data's renderer
  from the ego's simulated pose (and passed through the data's JPEG encoding), ``lidar2img`` and
  the other camera matrices as the reader builds them, the CAN-bus status of the simulated ego,
  the command from the route ahead by UniAD's rule and, for temporal policies, the previous
  keyframes of this very run; it returns six waypoints in the lidar frame, 0.5 s apart;
* after every step the criteria run: collisions (box overlap, ``datamodules.synthetic.collisions``,
  counted by :class:`~ma2t_pl.closed_loop.collisions.CollisionFilter`), red lights and stop signs
  (:mod:`~ma2t_pl.closed_loop.rules`), route completion and the distance outside the route's lanes
  (:mod:`~ma2t_pl.closed_loop.progress`), and the time limit, a blocked car and a deviation
  (:mod:`~ma2t_pl.closed_loop.termination`).

Everything is numpy and seeded by the route: the same route and policy give the same result.
"""

from __future__ import annotations

import copy
import io
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from datamodules.nuscenes_reader import pose_matrix
from datamodules.spec import ABILITIES, DEFAULT_IMAGE_SIZE, KEYFRAME_HZ, PLAN_STEPS
from datamodules.synthetic import scenarios
from datamodules.synthetic.agents import PEDESTRIAN, STATIC, Simulation
from datamodules.synthetic.collisions import box_corners, overlaps
from datamodules.synthetic.nuscenes_writer import JPEG_QUALITY
from datamodules.synthetic.render import Renderer, scene_renderer
from datamodules.synthetic.rig import LIDAR_TRANSLATION, lidar_calibration
from datamodules.synthetic.roads import APPROACH, LANE_WIDTH, PATH_STEP, lane_offsets
from datamodules.synthetic.scene_types import Frame
from datamodules.synthetic.traffic_control import YELLOW_STOP_DECEL, line_crossing, props_at
from datamodules.synthetic.world import (
    ANNOTATION_RADIUS,
    SIM_HZ,
    SceneSetup,
    agent_state,
    build_scene,
    render_rng,
)
from datamodules.targets import camera_targets, planning_command
from ma2t_pl.closed_loop import vehicle
from ma2t_pl.closed_loop.collisions import CollisionFilter
from ma2t_pl.closed_loop.controller import PIDController
from ma2t_pl.closed_loop.frames import Pose, lidar_to_world, replan_frame, world_to_lidar
from ma2t_pl.closed_loop.progress import RouteProgress
from ma2t_pl.closed_loop.route_planner import TargetPointPlanner, downsample_route
from ma2t_pl.closed_loop.rules import RedLightTest, StopSignTest
from ma2t_pl.closed_loop.scoring import TRAFFIC_SIGNS, Infraction, InfractionKind, RouteResult
from ma2t_pl.closed_loop.termination import OFFROAD_MAX_M, BlockedTest, RouteTimeout
from ma2t_pl.closed_loop.vehicle import VehicleState

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.policies import Policy
    from ma2t_pl.closed_loop.routes import RouteSpec

CONTROL_DT = 0.05  # s: Bench2Drive's step (20 Hz)
PLAN_EVERY = round(1.0 / KEYFRAME_HZ / CONTROL_DT)  # control steps per keyframe (10)
WAYPOINT_DT = 1.0 / KEYFRAME_HZ  # s between a plan's waypoints
LIDAR_AHEAD = LIDAR_TRANSLATION[0]  # m: the lidar origin ahead of the rear axle (0.94)
COMMAND_HORIZON_S = PLAN_STEPS * WAYPOINT_DT  # UniAD's command reads the plan's last point (3 s)
MIN_ROUTE_M = 20.0
MIN_END_SPEED = 2.0  # m/s: the expert passes a route's end moving
START_MARGIN_M = 5.0  # m beyond the comfortable stopping distance to the first stop line
ROUTE_STEP_M = 1.0  # Bench2Drive's route density
NODE_TURN = math.radians(15.0)  # a target node every this much of a curve
CONTACT_RANGE_M = 20.0  # centres farther apart than this cannot touch
COLLISION_MARGIN_M = 0.0  # any overlap is a contact, as CARLA's collision sensor


def fork(sim: Simulation) -> Simulation:
    """An independent copy of ``sim``'s state; the paths and actors (read-only) are shared."""
    memo: dict[int, Any] = {
        id(x): x for x in (sim.actors, sim.controls, sim.pts, sim.head, sim.vlim)
    }
    return copy.deepcopy(sim, memo)


def actor_kind(sim: Simulation, i: int) -> str:
    """The collision kind of actor ``i``: pedestrians, moving vehicles, and static objects.

    Parked vehicles, cones and barriers are ``static``: Bench2Drive's parked cars are static
    meshes (``static.prop.mesh``), whose collisions it counts as ``collisions_layout``.
    """
    if sim.kind[i] == PEDESTRIAN:
        return "pedestrian"
    return "static" if sim.kind[i] == STATIC else "vehicle"


class PathProjector:
    """Arc length and signed lateral offset of points on one path, searched near the last one."""

    def __init__(self, points: np.ndarray, s_start: float) -> None:
        self.points = points
        seg = np.diff(points, axis=0)
        self.tangent = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-9)
        self.index = int(round(s_start / PATH_STEP))

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """``(s, lateral)`` of ``xy``: arc length along the path and offset, right positive."""
        lo = max(self.index - 40, 0)
        hi = min(self.index + 80, len(self.tangent))
        d = np.linalg.norm(self.points[lo:hi] - xy, axis=1)
        i = lo + int(np.argmin(d))
        i = min(i, len(self.tangent) - 1)
        self.index = i
        r = xy - self.points[i]
        t = self.tangent[i]
        along = float(np.clip(r @ t, -PATH_STEP, 2 * PATH_STEP))
        lateral = float(t[1] * r[0] - t[0] * r[1])  # right of the tangent positive
        return i * PATH_STEP + along, lateral


@dataclass
class Route:
    """One route, ready to drive: its scene at the start and the route's geometry."""

    spec: RouteSpec
    setup: SceneSetup
    s_start: float  # the ego's arc length along its lane at the start (box centre)
    points: np.ndarray  # [N, 2] the route, every ROUTE_STEP_M along the ego's lane centre
    nodes: np.ndarray  # [K, 2] Bench2Drive's sparse route: the target points
    length_m: float
    first_junction_m: float | None  # along the route to its first stop line or junction
    lane_offset: float  # the ego lane's offset right of the road's centre line
    squares: list[tuple[np.ndarray, float, float]]  # junction squares: centre, yaw, half size
    speed_limit: float  # the road's (the scene's cruise speed)
    abilities: tuple[str, ...]  # what the world's expert met on it (route_abilities)
    expert_tags: tuple[str, ...]  # the causes that bound the world's expert on it

    @property
    def ego_path(self):
        return self.setup.actors[0].path


def build_route(spec: RouteSpec) -> Route:
    """The route of ``spec``: its scene, and the lane stretch the world's expert drives in
    ``spec.duration_s`` (the world's own ego, 10 Hz, on a copy of the scene)."""
    samples = max(1, round(spec.duration_s * KEYFRAME_HZ))
    return route_from_setup(spec, build_scene(spec.seed, spec.index, samples))


def route_from_setup(spec: RouteSpec, setup: SceneSetup) -> Route:
    """:func:`build_route` on a scene already built (a test may edit it first)."""
    ego = setup.actors[0]
    path = ego.path
    pre = fork(setup.simulation)
    tags: set[str] = set()
    for _ in range(round(spec.duration_s * SIM_HZ)):
        st = pre.state()
        pre.step(1.0 / SIM_HZ, st.xy[0])
        tags.add(pre.ego_cause)
    s0 = float(ego.s)
    length = float(pre.s[0]) - s0
    check_route(spec, setup, length, float(pre.v[0]))
    arcs = s0 + np.arange(0.0, length + 1e-6, ROUTE_STEP_M)
    points = path.pose(arcs)[0]
    layout = setup.layout
    hw = layout.half_width
    squares = []
    for p, pose in zip(layout.pieces, layout.poses, strict=False):
        if p.kind == "junction":
            yaw = float(pose[2])
            centre = pose[:2] + (APPROACH + hw) * np.array([np.cos(yaw), np.sin(yaw)])
            squares.append((centre, yaw, hw))
    # Bench2Drive's road option changes where the route enters and leaves a junction, and a
    # node every NODE_TURN of the road's curves: either keeps the target point on the road
    # instead of across a turn or a curve (docs/closed_loop.md)
    in_junction = np.array([in_squares(p, squares) for p in points])
    keep = np.zeros(len(points), dtype=bool)
    keep[1:] = in_junction[1:] != in_junction[:-1]
    heading = np.unwrap(path.pose(arcs)[1])
    turning = np.abs(np.diff(heading, prepend=heading[:1]))
    turned = np.floor(np.cumsum(turning) / NODE_TURN)  # 0, 1, 2, ... at every NODE_TURN
    keep[1:] |= turned[1:] != turned[:-1]
    nodes = points[downsample_route(points, 50.0, keep)]
    # the first junction: where the route first enters a junction square or crosses a stop
    # line (3-4.5 m before a square; CARLA's junctions begin at their stop lines)
    starts = [float(np.argmax(in_junction)) * ROUTE_STEP_M] if in_junction.any() else []
    for control in setup.controls:
        s = line_crossing(path, control)
        if s is not None and s0 < s <= s0 + length:
            starts.append(s - s0)
    first_junction = min(starts) if starts else None
    # the lane the route starts in (its path may pull out of it: datamodules.synthetic.maneuvers)
    start = points[0]
    lane = int(
        np.argmin([np.linalg.norm(f.points - start, axis=1).min() for f in layout.forward_lanes])
    )
    abilities = route_abilities(setup, s0, length, tags)
    return Route(
        spec=spec,
        setup=setup,
        s_start=s0,
        points=points,
        nodes=nodes,
        length_m=float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))),
        first_junction_m=first_junction,
        lane_offset=lane_offsets(layout.lanes)[lane],
        squares=squares,
        speed_limit=float(ego.desired_speed),
        abilities=abilities,
        expert_tags=tuple(sorted(t for t in tags if t)),
    )


def in_squares(point: np.ndarray, squares: list[tuple[np.ndarray, float, float]]) -> bool:
    """Whether ``point`` lies in one of the junction ``squares`` (centre, yaw, half size)."""
    for centre, yaw, half in squares:
        r = point - centre
        c, s = math.cos(yaw), math.sin(yaw)
        if abs(c * r[0] + s * r[1]) <= half and abs(-s * r[0] + c * r[1]) <= half:
            return True
    return False


def check_route(spec: RouteSpec, setup: SceneSetup, length: float, end_speed: float) -> None:
    """Refuse a scene that makes no fair route: the expert drives less than ``MIN_ROUTE_M``, it
    stands at the route's end (the end would lie in a queue or at a red light, where a car a
    metre behind the expert could never complete it), or the scene starts too close to a stop
    line to stop for it (Bench2Drive's routes start at rest, far from their scenarios)."""
    where = f"route {spec.route_id} (seed {spec.seed}, index {spec.index}, {spec.duration_s} s)"
    if length < MIN_ROUTE_M:
        raise ValueError(
            f"{where}: the world's expert drives only {length:.1f} m (at least {MIN_ROUTE_M} m "
            "make a route)"
        )
    if end_speed < MIN_END_SPEED:
        raise ValueError(
            f"{where}: the world's expert stands at the route's end ({end_speed:.2f} m/s)"
        )
    ego = setup.actors[0]
    front = ego.s + ego.size[1] / 2
    reach = ego.speed**2 / (2 * YELLOW_STOP_DECEL) + START_MARGIN_M
    for control in setup.controls:
        s = line_crossing(ego.path, control)
        if s is not None and front - 0.5 < s < front + reach:
            raise ValueError(
                f"{where}: starts {s - front:.1f} m before the stop line {control.token} at "
                f"{ego.speed:.1f} m/s, too close to stop for it"
            )


def route_abilities(setup: SceneSetup, s0: float, length: float, tags: set[str]) -> tuple[str, ...]:
    """Bench2Drive's abilities a route tests: ``traffic_signs`` when it crosses a stop line
    (a light of any colour or a stop sign), and the ability of every other cause tag that bound
    the world's expert on it (``scenarios.ABILITY_OF_TAG``: a runner, a pedestrian, a braking
    lead are ``emergency_brake``). The light and sign tags are left to the geometry: the world
    tags a line that holds a standing car from any distance, even one the route never reaches."""
    out = set()
    path = setup.actors[0].path
    for control in setup.controls:
        s = line_crossing(path, control)
        if s is not None and s0 < s <= s0 + length:
            out.add(TRAFFIC_SIGNS)
    for tag in tags:
        ability = scenarios.ABILITY_OF_TAG.get(tag)
        if ability is not None and ability != TRAFFIC_SIGNS:
            out.add(ability)
    return tuple(a for a in ABILITIES if a in out)


@dataclass
class Observation:
    """What a policy gets at a keyframe.

    ``batch`` is the spec layout with a batch of one (numpy): ``ego_status``, ``command``,
    ``lidar2global`` always; ``img``, ``lidar2img``, ``cam_intrinsic``, ``cam2lidar`` for a
    policy that needs images, and ``prev_*`` for one with a history. ``loop`` is the running
    simulation itself, for privileged policies (the expert) and the white-box attack's reference
    plan only. ``attacked_img`` is what an attacked model saw (the animation shows it).
    """

    time: float
    keyframe: int
    lidar_pose: Pose  # the lidar origin's world x, y and the ego's yaw
    ego: VehicleState
    batch: dict[str, np.ndarray]
    loop: ClosedLoop
    attacked_img: np.ndarray | None = None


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


def _jpeg_round_trip(img: np.ndarray) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    buf.seek(0)
    with Image.open(buf) as decoded:
        return np.asarray(decoded.convert("RGB"), dtype=np.uint8)


def ego_to_global(rear_axle: VehicleState) -> np.ndarray:
    """The ego pose matrix (rear axle, z = 0), as the data's ``ego_pose``."""
    out = np.eye(4)
    c, s = math.cos(rear_axle.yaw), math.sin(rear_axle.yaw)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = rear_axle.x, rear_axle.y
    return out


class ClosedLoop:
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

    # ----------------------------------------------------------------------- sensors
    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            setup, spec = self.route.setup, self.route.spec
            # the data's render stream: the same ground texture and lighting as the scene's
            # dataset images
            rng = render_rng(spec.seed, spec.index)
            self._renderer = scene_renderer(setup.map_geometry(), self.image_size, rng)
        return self._renderer

    def lidar_pose(self, state: VehicleState | None = None) -> Pose:
        """The lidar origin's world x, y and the ego's yaw: the frame plans are made in."""
        state = state or self.ego
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        return (state.x + LIDAR_AHEAD * c, state.y + LIDAR_AHEAD * s, state.yaw)

    def frame(self) -> Frame:
        """The current instant as the renderer's :class:`Frame` (the ego's pose, the road users
        within the data's annotation radius, the lights as they show now)."""
        st = self.sim.state()
        lamps = self.sim.brake_lights()
        agents = []
        for i, actor in enumerate(self.route.setup.actors[1:], start=1):
            distance = float(np.linalg.norm(st.xy[i] - st.xy[0]))
            if distance < ANNOTATION_RADIUS:
                agents.append(agent_state(actor, st, i, bool(lamps[i]), distance))
        return Frame(
            timestamp_us=round(self.time * 1e6),
            ego_translation=(self.ego.x, self.ego.y, 0.0),
            ego_yaw=self.ego.yaw,
            agents=agents,
            props=props_at(self.route.setup.controls, self.time),
        )

    def camera_inputs(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The six images (float32 [6, 3, H, W] in [0, 1]) and their camera matrices."""
        images = self.renderer.render(self.frame())
        rig = self.renderer.rig
        pixels = []
        for cam in rig:
            img = images[cam.channel]
            pixels.append(_jpeg_round_trip(img) if self.jpeg else img)
        img = np.stack(pixels).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        ego2global = ego_to_global(self.ego)
        cam2global = np.stack([ego2global @ pose_matrix(c.translation, c.rotation) for c in rig])
        size = np.array([self.image_size] * len(rig), np.float64)
        matrices = camera_targets(
            ego2global @ self._lidar,
            cam2global,
            np.stack([c.intrinsic for c in rig]),
            size,
            self.image_size,
        )
        return img, matrices

    def ego_status(self) -> np.ndarray:
        """The CAN bus status of the simulated ego (``spec.EGO_STATUS_FIELDS``): its speed now,
        its acceleration and yaw rate over the last step, the lateral acceleration
        ``speed x yaw rate``, as the data's CAN bus expansion gives them."""
        e = self.ego
        return np.array([e.speed, e.accel, e.speed * e.yaw_rate, e.yaw_rate], np.float32)

    def command(self) -> int:
        """UniAD's command on the route ahead: its point where the current speed takes the car
        in 3 s, in the lidar frame (x >= 2 m RIGHT, <= -2 m LEFT, else FORWARD)."""
        s, _ = self.projector.project(self.ego.centre())
        ahead = self.route.ego_path.pose(s + self.ego.speed * COMMAND_HORIZON_S)[0]
        point = world_to_lidar(ahead[None], self.lidar_pose())
        return planning_command(point, np.ones(1))

    def observe(self, keyframe: int, policy: Policy) -> Observation:
        ego2global = ego_to_global(self.ego)
        lidar2global = ego2global @ self._lidar
        batch: dict[str, np.ndarray] = {
            "ego_status": self.ego_status()[None],
            "command": np.array([self.command()], np.int64),
            "lidar2global": lidar2global[None].astype(np.float32),
        }
        if policy.needs_images:
            img, matrices = self.camera_inputs()
            batch["img"] = img[None]
            for key, value in matrices.items():
                batch[key] = value[None]
            if policy.history:
                batch.update(self._previous(keyframe, img, matrices["lidar2img"], lidar2global))
        return Observation(self.time, keyframe, self.lidar_pose(), self.ego, batch, self)

    def _previous(
        self, keyframe: int, img: np.ndarray, lidar2img: np.ndarray, lidar2global: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The previous keyframes of this run, nearest first, as the dataset gives them: before
        the first keyframe the first one repeats with ``prev_valid`` False."""
        current = {"img": img, "lidar2img": lidar2img, "lidar2global": lidar2global}
        self._history.append((keyframe, current))
        known = dict(self._history)
        steps = range(1, self.history_frames + 1)
        prev = [known[max(keyframe - s, 0)] for s in steps]
        now = np.linalg.inv(lidar2global)
        first = max(keyframe - self.history_frames, 0)
        self._history = [(k, v) for k, v in self._history if k >= first or k == 0]
        return {
            "prev_img": np.stack([p["img"] for p in prev])[None],
            "prev_lidar2img": np.stack([p["lidar2img"] for p in prev])[None],
            "prev2lidar": np.stack([now @ p["lidar2global"] for p in prev])[None].astype(
                np.float32
            ),
            "prev_valid": np.array([[keyframe - s >= 0 for s in steps]]),
        }

    # ----------------------------------------------------------------------- the run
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
