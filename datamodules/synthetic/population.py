"""The road users of a scene: traffic around the ego's route, parked cars, sites and pedestrians.

The ego's lane gets leads (often braking) and a follower, the other lanes same-direction and
oncoming traffic over the whole stretch the ego covers, junctions cross traffic; the shoulders
parked vehicles, construction sites and cyclists; crossings and sidewalks pedestrians, some of
whom step onto the road as the ego approaches. Every actor has a nuScenes class at its mean size.
"""

from __future__ import annotations

import numpy as np

from datamodules.synthetic.agents import PEDESTRIAN, STATIC, VEHICLE, Actor
from datamodules.synthetic.roads import PATH_EXTENSION, PATH_STEP, Layout, Path, resample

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


class Spawner:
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


LEAD_EVENT_P = 0.25  # chance that a lead in the ego's lane stops or slows hard at a random time


def populate(sp: Spawner, lay: Layout, ego: Actor, cruise: float, duration: float) -> None:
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

    # ego lane: up to two leads (sometimes braking for no cause the cameras could show in
    # advance: rare, or the ego's future would be mostly chance) and a follower
    ahead = ego.s
    for _ in range(int(rng.choice([0, 1, 1, 2]))):
        ahead += float(rng.uniform(14.0, 32.0))
        vehicle(ego_path, ahead, cruise * float(rng.uniform(0.7, 1.0)), LEAD_EVENT_P)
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


def _park(sp: Spawner, category: str, shoulder_xy: np.ndarray, yaw: float) -> None:
    """A parked vehicle on the shoulder, pushed outwards so its inner side clears the lane."""
    actor = sp.add(category, STATIC, parked=True)
    shift = actor.size[0] / 2 - 0.85  # the shoulder path runs 1.1 m outside the outer lane
    xy = shoulder_xy + shift * np.array([np.sin(yaw), -np.cos(yaw)])
    actor.static_pose = (float(xy[0]), float(xy[1]), yaw)


def _populate_roadside(sp: Spawner, lay: Layout, span, route_xy, duration: float) -> None:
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
    sp: Spawner, centre: np.ndarray, heading: float, half: float, trigger: float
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
    sp: Spawner, lay: Layout, ego: Actor, span, route_xy, cruise: float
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
