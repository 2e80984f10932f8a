"""The catalogue's manoeuvres: scenarios in which the ego must enter another traffic stream.

* ``broken_down_vehicle`` and ``construction_zone`` (overtaking): a stopped vehicle or a taper
  of cones with a barrier blocks the ego's lane on a straight stretch; the ego pulls out into
  the neighbouring lane (the oncoming one on a single-lane road) and back once past it, when
  that lane is free long enough, and waits behind the obstacle otherwise;
* ``parking_exit`` (merging): the ego starts parked on the shoulder and pulls out into the flow
  of its lane when a gap comes;
* ``unprotected_left_turn`` (give way): at a signalised left turn, oncoming through traffic
  has the same green as the ego, which waits in the junction until that traffic leaves it a
  gap or is held by its red.

Each places its actors and returns a :class:`Manoeuvre`; :func:`gates` turns the manoeuvres
into the ego's :class:`~datamodules.synthetic.maneuvers.Gate` s once the scene's actors are final.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datamodules.synthetic.agents import PEDESTRIAN, STATIC, VEHICLE, Actor
from datamodules.synthetic.maneuvers import (
    LANE_CONFLICT_RADIUS,
    SHIFT_LENGTH,
    Gate,
    gate_for,
    shifted_path,
)
from datamodules.synthetic.placement import Placement
from datamodules.synthetic.roads import (
    APPROACH,
    ONCOMING_ARM,
    PATH_EXTENSION,
    PATH_STEP,
    Layout,
    Path,
    has_oncoming_arm,
    lane_offsets,
    resample,
)
from datamodules.synthetic.traffic_control import StopControl, line_crossing

CATALOGUE: dict[str, str] = {
    "broken_down_vehicle": "overtaking",
    "construction_zone": "overtaking",
    "parking_exit": "merging",
    "unprotected_left_turn": "give_way",
}
TAGS: dict[str, str] = {  # the cause tag of each ability's wait or manoeuvre
    "static_obstacle": "overtaking",
    "merge_gap": "merging",
    "oncoming_traffic": "give_way",
}
OBSTACLE_P = 0.3
PARKING_EXIT_P = 0.12
OBSTACLE_STRAIGHT = (100.0, 130.0)  # m of first straight for an obstacle and the pull-out
PARKING_STRAIGHT = (40.0, 60.0)
ONCOMING_P = 0.85  # of the signalised left turns the route meets
KEEP_CLEAR = 15.0  # m between a pull-out and a zebra crossing (junction pieces are excluded)
OBSTACLE_TRIES = 8  # places along the route tried for an obstacle with plain road round it
OBSTACLE_CLEARANCE = 3.0  # m between an obstacle and the start or end of the shift round it
PARKING_SHIFT = 12.0  # m: a pull-out from standstill is short
PULL_OUT_OFFSET = 1.0  # m off its own lane from which the ego is in the other stream
GIVE_WAY_RADIUS = 4.0  # m: a turning box sweeps wider than a lane
ONCOMING_SPEED = (7.0, 11.0)  # m/s


@dataclass
class Manoeuvre:
    """A placed manoeuvre, its gate still to be built: the stretch ``zone`` of the ego's path,
    the cause ``tag``, the lane it leaves (``base``: its traffic is no conflicting stream) and
    where the ego waits (``s_gate``, its front; None: before the first conflict)."""

    name: str
    tag: str
    zone: tuple[float, float]
    base: Path | None = None
    radius: float = LANE_CONFLICT_RADIUS
    s_gate: float | None = None
    streams: tuple[Path, ...] | None = None  # only these paths conflict (None: every path)


@dataclass(frozen=True)
class Plan:
    """Which manoeuvres a scene tries, drawn before its road is laid: a pull-out needs a long
    first straight (and a parking exit the outer lane)."""

    parking_exit: bool
    obstacle: bool
    oncoming: bool

    def first_straight(self, default: tuple[float, float]) -> tuple[float, float]:
        """Metres of straight road the route starts with."""
        if self.obstacle:
            return OBSTACLE_STRAIGHT
        return PARKING_STRAIGHT if self.parking_exit else default


def plan(rng: np.random.Generator) -> Plan:
    exit_ = bool(rng.random() < PARKING_EXIT_P)
    obstacle = not exit_ and bool(rng.random() < OBSTACLE_P)
    return Plan(exit_, obstacle, bool(rng.random() < ONCOMING_P))


def place(scene: Placement, reach: float, planned: Plan) -> list[Manoeuvre]:
    """The ``planned`` manoeuvres that fit the scene, placed into its spawner's traffic."""
    sp, layout, ego = scene.spawner, scene.layout, scene.ego
    placed = []
    if planned.parking_exit and ego.path is layout.forward_lanes[0]:
        placed.append(_parking_exit(sp, layout, ego, scene.cruise))
    if planned.obstacle:
        placed.append(_obstacle(sp, layout, ego, reach))
    if planned.oncoming:
        placed.append(_unprotected_left(sp, layout, scene.controls, ego, reach))
    return [m for m in placed if m is not None]


def gates(manoeuvres: list[Manoeuvre], actors: list[Actor]) -> list[Gate]:
    """The ego's gates: each manoeuvre against every moving vehicle that may cross it."""
    ego = actors[0]
    out = []
    for m in manoeuvres:
        streams = [
            (i, a.path)
            for i, a in enumerate(actors[1:], start=1)
            if a.kind == VEHICLE
            and a.path is not None
            and a.path is not m.base
            and (m.streams is None or any(a.path is p for p in m.streams))
        ]
        out.append(
            gate_for(
                m.tag,
                ego.path,  # type: ignore[arg-type]
                m.zone,
                streams,  # type: ignore[arg-type]
                ego_rear=ego.size[1] / 2,
                radius=m.radius,
                min_offset=PULL_OUT_OFFSET if m.base is not None else None,
                base=m.base,
                s_gate=m.s_gate,
            )
        )
    return out


def _plain_road(layout: Layout, path: Path, s0: float, s1: float) -> bool:
    """The stretch ``s0``-``s1`` of ``path`` lies on plain road: no junction piece, and
    ``KEEP_CLEAR`` from every zebra crossing."""
    k = np.arange(int(s0 / PATH_STEP), int(s1 / PATH_STEP) + 1)
    if k[0] < 0 or k[-1] >= len(path.points):
        return False
    pieces = path.piece[k]
    if (pieces < 0).any() or any(layout.pieces[p].kind == "junction" for p in set(pieces.tolist())):
        return False
    if not layout.crossings:
        return True
    centres = np.array([c.center for c in layout.crossings])
    dist = np.linalg.norm(path.points[k][:, None] - centres[None], axis=-1).min()
    return bool(dist > KEEP_CLEAR)


def _remove(sp: Any, drop: list[Actor]) -> None:
    ids = {id(a) for a in drop}
    sp.actors[:] = [a for a in sp.actors if id(a) not in ids]


def _near(actor: Actor, points: np.ndarray, radius: float) -> bool:
    """Any point of ``actor``'s path (or its parked pose) within ``radius`` of ``points``."""
    own = actor.path.points if actor.path is not None else np.array([actor.static_pose[:2]])
    step = max(1, len(own) // 400)
    dist = np.linalg.norm(own[::step, None] - points[None, ::4], axis=-1)
    return bool(dist.min() < radius)


def _obstacle(sp: Any, layout: Layout, ego: Actor, reach: float) -> Manoeuvre | None:
    """A broken-down vehicle or a construction zone in the ego's lane, and the pull-out round it."""
    rng = sp.rng
    lane: Path = ego.path  # type: ignore[assignment]
    if reach < 80.0:
        return None
    if layout.lanes == 1:
        target = layout.backward_lanes[0]
    else:
        own = next(i for i, p in enumerate(layout.forward_lanes) if p is lane)
        target = layout.forward_lanes[1 - own]
    construction = bool(rng.random() < 0.5)
    half = 6.5 if construction else 3.5
    for s_obstacle in ego.s + rng.uniform(45.0, min(120.0, reach - 30.0), size=OBSTACLE_TRIES):
        s_out = s_obstacle - half - OBSTACLE_CLEARANCE - SHIFT_LENGTH
        s_back = s_obstacle + half + OBSTACLE_CLEARANCE
        if s_out > ego.s + 15.0 and _plain_road(
            layout, lane, s_out - 5.0, s_back + SHIFT_LENGTH + 5.0
        ):
            break
    else:
        return None
    path = shifted_path(lane, target, s_out, s_back)
    side = float(np.sign(np.median(_offsets(lane, path, s_out + SHIFT_LENGTH, s_back))))
    zone_points = path.pose(np.arange(s_out, s_back + SHIFT_LENGTH, 1.0))[0]
    # traffic of the ego's lane stuck behind the obstacle, and walkers crossing the stretch
    stuck = [
        a
        for a in sp.actors[1:]
        if (a.path is lane and ego.s < a.s < s_obstacle + half + 5.0)
        or (a.kind == PEDESTRIAN and a.trigger is not None and _near(a, zone_points, 8.0))
    ]
    if layout.lanes == 1:  # gaps in the oncoming traffic, so that passing is sometimes possible
        stuck += [a for a in sp.actors[1:] if a.path is target and rng.random() < 0.5]
    _remove(sp, stuck)
    xy, heading = lane.pose(s_obstacle)
    right = np.array([np.sin(heading), -np.cos(heading)])
    forward = np.array([np.cos(heading), np.sin(heading)])
    if construction:
        for k in range(5):  # the taper, from the far edge to the passing side
            u = k / 4
            at = xy + forward * (-half + 4.0 * u) + right * side * (-1.5 + 2.9 * u)
            sp.add("movable_object.trafficcone", STATIC, static_pose=(*at, float(heading)))
        for k in range(4):  # the closed lane's edge on the passing side
            at = xy + forward * (-half + 6.0 + 2.5 * k) + right * side * 1.4
            sp.add("movable_object.trafficcone", STATIC, static_pose=(*at, float(heading)))
        at = xy + forward * (-half + 4.5)
        sp.add("movable_object.barrier", STATIC, static_pose=(*at, float(heading)))
        name = "construction_zone"
    else:
        category = "vehicle.car" if rng.random() < 0.8 else "vehicle.truck"
        car = sp.add(category, STATIC)
        at = xy - right * side * 0.3
        car.static_pose = (float(at[0]), float(at[1]), float(heading + rng.uniform(-0.08, 0.08)))
        name = "broken_down_vehicle"
    ego.path = path
    return Manoeuvre(name, "static_obstacle", (s_out, s_back + SHIFT_LENGTH), lane, s_gate=s_out)


def _offsets(lane: Path, path: Path, s0: float, s1: float) -> np.ndarray:
    """Signed lateral offsets (right positive) of ``path`` from ``lane`` between ``s0`` and
    ``s1`` (equal arc lengths: the paths coincide before the shift)."""
    s = np.arange(s0, s1, 1.0)
    a, heading = lane.pose(s)
    b, _ = path.pose(s)
    return np.einsum("ij,ij->i", b - a, np.stack([np.sin(heading), -np.cos(heading)], axis=-1))


def _parking_exit(sp: Any, layout: Layout, ego: Actor, cruise: float) -> Manoeuvre | None:
    """The ego parked on the shoulder, a flow of traffic behind it in the lane it pulls into."""
    rng = sp.rng
    lane: Path = ego.path  # type: ignore[assignment]
    shoulder = layout.shoulders[0]
    s_out = ego.s + 1.0
    if not _plain_road(layout, shoulder, ego.s - 10.0, s_out + PARKING_SHIFT + 5.0):
        return None
    path = shifted_path(shoulder, lane, s_out, None, PARKING_SHIFT)
    spot = path.pose(np.arange(ego.s - 15.0, s_out + PARKING_SHIFT + 8.0, 1.0))[0]
    _remove(
        sp,
        [
            a
            for a in sp.actors[1:]
            if (a.kind == STATIC and _near(a, spot, 3.5))
            or (a.path is shoulder and abs(a.s - ego.s) < 40.0)
        ],
    )
    # the flow it waits for: short, so that the wait ends within a scene and the keyframes
    # before the pull-out show the gap arriving
    s = ego.s - float(rng.uniform(6.0, 15.0))
    for _ in range(int(rng.integers(1, 3))):
        speed = cruise * float(rng.uniform(0.8, 1.05))
        sp.vehicle("vehicle.car", lane, s, speed, speed)
        s -= float(rng.uniform(12.0, 30.0))
    for a in sp.actors[1:]:
        if a.path is lane:
            a.events = []  # no lead stopping dead in front of the exit: the flow keeps moving
    ego.path, ego.speed = path, 0.0
    front = ego.size[1] / 2
    zone = (s_out, s_out + PARKING_SHIFT + 5.0)
    return Manoeuvre("parking_exit", "merge_gap", zone, shoulder, s_gate=ego.s + front + 2.0)


def oncoming_through_path(layout: Layout, junction: int, lane: int) -> Path:
    """Through traffic from the far arm of left-turn junction ``junction`` in road lane
    ``lane`` (0 outermost): straight across the square, then back along the route's
    oncoming lane."""
    pose = layout.poses[junction]
    far = APPROACH + 2 * layout.half_width + ONCOMING_ARM
    offset = lane_offsets(layout.lanes)[lane]
    local = np.stack(
        [np.linspace(far, 0.0, int(far / 0.25) + 1), np.full(int(far / 0.25) + 1, offset)], 1
    )
    c, s = np.cos(pose[2]), np.sin(pose[2])
    straight = pose[:2] + local @ np.array([[c, s], [-s, c]])
    back = layout.backward_lanes[lane]
    after = int(np.flatnonzero(back.piece == junction).max()) + 1
    points = np.concatenate([straight, back.points[after:]])
    labels = np.concatenate([np.full(len(straight), junction), back.piece[after:]])
    return resample(points, labels)


def _unprotected_left(
    sp: Any, layout: Layout, controls: list[StopControl], ego: Actor, reach: float
) -> Manoeuvre | None:
    """Oncoming through traffic at the first signalised left turn within ``reach``."""
    rng = sp.rng
    path: Path = ego.path  # type: ignore[assignment]
    for control in controls:
        piece = layout.pieces[control.junction]
        s_line = line_crossing(path, control)
        if not has_oncoming_arm(piece) or s_line is None or not ego.s < s_line < ego.s + reach:
            continue
        streams = []
        for lane in range(layout.lanes):
            oncoming = oncoming_through_path(layout, control.junction, lane)
            streams.append(oncoming)
            s = PATH_EXTENSION - float(rng.uniform(0.0, 30.0))
            while s < PATH_EXTENSION + ONCOMING_ARM - 20.0:
                speed = float(rng.uniform(*ONCOMING_SPEED))
                sp.vehicle("vehicle.car", oncoming, s, speed, speed)
                s += float(rng.uniform(14.0, 40.0))
        inside = np.flatnonzero(path.piece == control.junction) * PATH_STEP
        zone = (float(inside.min()), float(inside.max()))
        return Manoeuvre(
            "unprotected_left_turn",
            "oncoming_traffic",
            zone,
            radius=GIVE_WAY_RADIUS,
            streams=tuple(streams),
        )
    return None
