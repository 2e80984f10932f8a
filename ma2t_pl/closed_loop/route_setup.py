"""A route ready to drive, built from a scene of the world: its lane stretch, nodes and junctions.

:func:`build_route` runs the world's own expert ego on a :func:`fork` of the scene for the
route's duration; the stretch of lane it covers is the route, with Bench2Drive's sparse target
nodes, the junction squares, the first junction, the abilities it tests and the causes that bound
the expert. :func:`check_route` refuses a scene that makes no fair route;
:class:`PathProjector` gives a point's arc length and lateral offset along the ego's lane.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from datamodules.spec import ABILITIES, KEYFRAME_HZ
from datamodules.synthetic import scenarios
from datamodules.synthetic.agents import Simulation
from datamodules.synthetic.roads import APPROACH, PATH_STEP, lane_offsets
from datamodules.synthetic.traffic_control import YELLOW_STOP_DECEL, line_crossing
from datamodules.synthetic.world import (
    SIM_HZ,
    SceneSetup,
    build_scene,
)
from ma2t_pl.closed_loop.route_planner import downsample_route
from ma2t_pl.closed_loop.scoring import TRAFFIC_SIGNS

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.routes import RouteSpec


MIN_ROUTE_M = 20.0
MIN_END_SPEED = 2.0  # m/s: the expert passes a route's end moving
START_MARGIN_M = 5.0  # m beyond the comfortable stopping distance to the first stop line
ROUTE_STEP_M = 1.0  # Bench2Drive's route density
NODE_TURN = math.radians(15.0)  # a target node every this much of a curve


def fork(sim: Simulation) -> Simulation:
    """An independent copy of ``sim``'s state; the paths and actors (read-only) are shared."""
    memo: dict[int, Any] = {
        id(x): x for x in (sim.actors, sim.controls, sim.pts, sim.head, sim.vlim)
    }
    return copy.deepcopy(sim, memo)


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
