"""Procedural road layouts: a route of straights, curves and junctions with its lanes and map.

A layout is built like a turtle drawing: a list of pieces (straight, curve, junction with a left,
right or straight crossing) is laid end to end along a *spine*, the road's centre line. Every lane,
shoulder and sidewalk is the spine offset sideways, except inside junctions where a path at offset
``o`` turns along a line-arc-line corner, so all paths of a layout stay consistent. The map
(drivable area, dividers, zebra crossings, and the lanes with their centrelines in closed form as
arcline paths) comes from the same pieces, in the global frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datamodules.synthetic import arclines
from datamodules.synthetic.scene_types import LaneGeometry, MapGeometry

LANE_WIDTH = 3.5
SHOULDER = 2.2  # drivable strip right of the outer lane, where cars park
APPROACH = 10.0  # straight road in a junction piece before and after the crossing square
STUB = 40.0  # length of the cross-road arms the route does not take
# the arm straight ahead of a signalised left turn: long enough to show the oncoming traffic
# the ego must let by (datamodules.synthetic.maneuver_scenarios)
ONCOMING_ARM = 90.0
PATH_STEP = 0.5  # metres between path points
PATH_EXTENSION = 120.0  # straight run added at both ends so agents never leave their path


@dataclass
class Path:
    """A polyline resampled every ``PATH_STEP`` metres; agents move along it by arc length."""

    points: np.ndarray  # [N, 2]
    heading: np.ndarray  # [N]
    piece: np.ndarray  # [N] index of the layout piece, -1 on the extensions

    @property
    def length(self) -> float:
        return (len(self.points) - 1) * PATH_STEP

    def pose(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions [..., 2] and headings at arc lengths ``s`` (clamped to the path)."""
        u = np.clip(np.asarray(s, dtype=np.float64) / PATH_STEP, 0, len(self.points) - 1.000001)
        i = u.astype(np.int64)
        f = (u - i)[..., None]
        xy = self.points[i] * (1 - f) + self.points[i + 1] * f
        return xy, self.heading[i]

    def speed_limit(self, lateral_accel: float, decel: float, v_max: float) -> np.ndarray:
        """Per-point speed that keeps lateral acceleration bounded, braking ahead of curves."""
        k = 4  # measure the turn over 4 m so polyline joints do not look like sharp bends
        h = np.concatenate(
            [np.full(k, self.heading[0]), self.heading, np.full(k, self.heading[-1])]
        )
        curvature = np.abs(np.angle(np.exp(1j * (h[2 * k :] - h[: -2 * k])))) / (2 * k * PATH_STEP)
        limit = np.minimum(np.sqrt(lateral_accel / np.maximum(curvature, 1e-6)), v_max)
        for i in range(len(limit) - 2, -1, -1):  # backward pass: reachable by braking at `decel`
            limit[i] = min(limit[i], np.sqrt(limit[i + 1] ** 2 + 2 * decel * PATH_STEP))
        return limit


@dataclass(frozen=True)
class Piece:
    kind: str  # "line", "arc" or "junction"
    length: float = 0.0  # line
    radius: float = 0.0  # arc
    angle: float = 0.0  # arc (signed, left positive)
    turn: int = 0  # junction: +1 left, -1 right, 0 straight
    crossing_before: bool = False  # zebra crossing before the junction square / mid-line
    crossing_after: bool = False
    control: str = ""  # junction: "light" (signalised), "stop" (stop signs on the route), ""


@dataclass
class Crossing:
    """A zebra crossing: where pedestrians walk across the road."""

    center: np.ndarray  # [2]
    road_heading: float
    half_length: float  # half the crossed road width, metres


@dataclass
class Layout:
    """Everything a scene needs from its roads."""

    lanes: int  # per direction
    half_width: float  # half of the drivable width (lanes + shoulder)
    pieces: list[Piece]
    map: MapGeometry
    forward_lanes: list[Path]  # ego direction, index 0 = outermost (rightmost)
    backward_lanes: list[Path]  # oncoming, index 0 = outermost
    shoulders: list[Path]  # right shoulder (ego direction), left shoulder (oncoming)
    sidewalks: list[Path]  # right and left sidewalk, in the ego direction
    cross_lanes: list[Path] = field(default_factory=list)  # through traffic on junction crossroads
    crossings: list[Crossing] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)  # each piece's start pose (x, y, yaw)
    cross_lane_piece: list[int] = field(default_factory=list)  # the junction of each cross lane


def _rot(h: float) -> np.ndarray:
    return np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])


def _line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.25)) + 1)
    return a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]


def _corner(start: np.ndarray, corner: np.ndarray, end: np.ndarray, radius: float) -> np.ndarray:
    """Line -> tangent arc -> line through a 90 degree corner (local piece frame)."""
    d_in = (corner - start) / np.linalg.norm(corner - start)
    d_out = (end - corner) / np.linalg.norm(end - corner)
    t1, t2 = corner - radius * d_in, corner + radius * d_out
    left = np.cross(d_in, d_out) > 0
    normal = np.array([-d_in[1], d_in[0]]) * (1 if left else -1)
    centre = t1 + radius * normal
    a0 = np.arctan2(*(t1 - centre)[::-1])
    a1 = a0 + (np.pi / 2 if left else -np.pi / 2)
    ang = np.linspace(a0, a1, max(8, int(radius * np.pi / 2 / 0.25)))
    arc = centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return np.concatenate([_line(start, t1), arc, _line(t2, end)])


def _piece_local(piece: Piece, offset: float, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of the path at lateral ``offset`` (right positive) in the piece's local frame,
    and the piece's end pose (x, y, heading)."""
    if piece.kind == "line":
        pts = _line(np.array([0.0, -offset]), np.array([piece.length, -offset]))
        return pts, np.array([piece.length, 0.0, 0.0])
    if piece.kind == "arc":
        sign = np.sign(piece.angle)
        t = np.linspace(0.0, abs(piece.angle), max(4, int(abs(piece.angle) * piece.radius / 0.25)))
        r = piece.radius + sign * offset
        pts = np.stack([r * np.sin(t), sign * (piece.radius - r * np.cos(t))], axis=1)
        end = np.array(
            [
                piece.radius * np.sin(abs(piece.angle)),
                sign * piece.radius * (1 - np.cos(piece.angle)),
                piece.angle,
            ]
        )
        return pts, end
    cx = APPROACH + half_width
    reach = APPROACH + half_width
    start = np.array([0.0, -offset])
    if piece.turn == 0:
        return _line(start, np.array([2 * reach, -offset])), np.array([2 * reach, 0.0, 0.0])
    s = float(piece.turn)  # +1 left, -1 right
    corner = np.array([cx + s * offset, -offset])
    end = np.array([cx + s * offset, s * reach])
    radius = half_width + s * offset + APPROACH / 2
    return _corner(start, corner, end, radius), np.array([cx, s * reach, s * np.pi / 2])


def has_oncoming_arm(piece: Piece) -> bool:
    """A signalised left turn: its straight-on arm carries oncoming through traffic."""
    return piece.kind == "junction" and piece.turn == 1 and piece.control == "light"


def lane_offsets(lanes: int) -> list[float]:
    """Lateral offsets (right positive) of the centrelines of ``lanes`` lanes of one direction
    from the road's centre line, outermost first."""
    return [LANE_WIDTH * (lanes - k - 0.5) for k in range(lanes)]


def _piece_arclines(
    piece: Piece, offset: float, half_width: float
) -> list[tuple[arclines.Pose, str, float, list[float]]]:
    """The path at lateral ``offset`` through one piece as arclines (start pose, shape, radius,
    segment lengths) in the piece's local frame: the closed form of :func:`_piece_local`."""
    start = (0.0, -offset, 0.0)
    straight = arclines.STRAIGHT_RADIUS
    if piece.kind == "line":
        return [(start, "LSL", straight, [0.0, piece.length, 0.0])]
    if piece.kind == "arc":
        sign = float(np.sign(piece.angle))
        radius = piece.radius + sign * offset
        shape = "LSL" if sign > 0 else "RSR"
        return [(start, shape, radius, [radius * abs(piece.angle), 0.0, 0.0])]
    reach = APPROACH + half_width
    if piece.turn == 0:
        return [(start, "LSL", straight, [0.0, 2 * reach, 0.0])]
    s = float(piece.turn)
    radius = half_width + s * offset + APPROACH / 2  # as in _piece_local's corner
    shape = "LSL" if s > 0 else "RSR"
    exit_start = (APPROACH + half_width + s * offset, -offset + s * radius, s * np.pi / 2)
    return [
        (start, shape, radius, [0.0, APPROACH / 2, radius * np.pi / 2]),
        (exit_start, "LSL", straight, [0.0, APPROACH / 2, 0.0]),
    ]


def _global_pose(local: arclines.Pose, pose: np.ndarray) -> arclines.Pose:
    xy = _to_global(np.array([local[:2]]), pose)[0]
    return (float(xy[0]), float(xy[1]), float(pose[2] + local[2]))


def _lane_polygon(lane: list[dict]) -> np.ndarray:
    """The ring a lane's width either side of its centreline."""
    poses = arclines.discretize_lane(lane, 1.0)
    left = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], axis=1) * (LANE_WIDTH / 2)
    return np.concatenate([poses[:, :2] - left, (poses[:, :2] + left)[::-1]])


def _add_lanes(layout: Layout, poses: list[np.ndarray]) -> None:
    """Every route lane, both directions, one ``lane`` per piece (a junction piece's: a
    ``lane_connector``), each continued by the next piece's."""
    centres = lane_offsets(layout.lanes)
    for offset, backward in [(c, False) for c in centres] + [(-c, True) for c in centres]:
        chain = []
        for piece, pose in zip(layout.pieces, poses, strict=False):
            lane = [
                arclines.make_arcline(_global_pose(start, pose), shape, radius, lengths)
                for start, shape, radius, lengths in _piece_arclines(
                    piece, offset, layout.half_width
                )
            ]
            chain.append((lane, piece.kind == "junction"))
        if backward:
            chain = [(arclines.reverse(lane), junction) for lane, junction in reversed(chain)]
        first = len(layout.map.lanes)
        for k, (lane, junction) in enumerate(chain):
            after = [first + k + 1] if k + 1 < len(chain) else []
            layout.map.lanes.append(LaneGeometry(lane, _lane_polygon(lane), junction, after))


def _poses(pieces: list[Piece], start: np.ndarray, half_width: float) -> list[np.ndarray]:
    poses = [start]
    for piece in pieces:
        _, end = _piece_local(piece, 0.0, half_width)
        x, y, h = poses[-1]
        xy = np.array([x, y]) + _rot(h) @ end[:2]
        poses.append(np.array([xy[0], xy[1], h + end[2]]))
    return poses


def _to_global(pts: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return pose[:2] + pts @ _rot(pose[2]).T


def build_path(
    pieces: list[Piece], poses: list[np.ndarray], offset: float, half_width: float, reverse: bool
) -> Path:
    """The path at lateral ``offset`` along the whole layout, resampled and extended."""
    chunks, labels = [], []
    for k, (piece, pose) in enumerate(zip(pieces, poses, strict=False)):
        local, _ = _piece_local(piece, offset, half_width)
        chunks.append(_to_global(local, pose))
        labels.append(np.full(len(local), k))
    pts, lab = np.concatenate(chunks), np.concatenate(labels)
    if reverse:
        pts, lab = pts[::-1], lab[::-1]
    return resample(pts, lab)


def resample(pts: np.ndarray, labels: np.ndarray | None = None) -> Path:
    """Uniform ``PATH_STEP`` resampling with straight extensions at both ends."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    pts = pts[keep]
    labels = np.zeros(len(pts), dtype=np.int64) if labels is None else labels[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    d0 = (pts[1] - pts[0]) / np.linalg.norm(pts[1] - pts[0])
    d1 = (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
    e = PATH_EXTENSION
    grid = np.arange(-e, s[-1] + e + PATH_STEP, PATH_STEP)
    inside = np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], axis=1)
    before, after = grid < 0, grid > s[-1]
    inside[before] = pts[0] + grid[before, None] * d0
    inside[after] = pts[-1] + (grid[after, None] - s[-1]) * d1
    lab = labels[np.clip(np.searchsorted(s, grid), 0, len(labels) - 1)]
    lab = np.where(before | after, -1, lab)
    diff = np.gradient(inside, axis=0)
    return Path(inside, np.arctan2(diff[:, 1], diff[:, 0]), lab)


def _offset_line(pts: np.ndarray, offset: float) -> np.ndarray:
    """Shift a polyline sideways (right positive)."""
    d = np.gradient(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return pts + offset * np.stack([d[:, 1], -d[:, 0]], axis=1)


def _rect(pose: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    local = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    return _to_global(local, pose)


# junction control -> probability: every junction is controlled, most by lights, so that a
# route meets lights and the crossroad never crosses the ego's path unannounced
JUNCTION_CONTROLS: dict[str, float] = {"light": 0.7, "stop": 0.3}


def random_pieces(
    rng: np.random.Generator,
    route_length: float,
    half_width: float,
    junction_p: float = 0.4,
    first_line: tuple[float, float] = (25.0, 45.0),
) -> list[Piece]:
    """A route of about ``route_length`` metres that never turns back on itself; ``junction_p``
    is the chance of each piece after the first straight (``first_line`` metres) being a
    junction."""
    pieces: list[Piece] = [Piece("line", length=float(rng.uniform(*first_line)))]
    total, heading = pieces[0].length, 0.0
    other = (1.0 - junction_p) / 2
    controls = list(JUNCTION_CONTROLS)
    while total < route_length:
        kind = rng.choice(["line", "arc", "junction"], p=[other, other, junction_p])
        if kind == "line":
            mid = bool(rng.random() < 0.25)
            piece = Piece("line", length=float(rng.uniform(20, 60)), crossing_before=mid)
            total += piece.length
        elif kind == "arc":
            angle = float(rng.uniform(0.4, 1.2)) * rng.choice([-1.0, 1.0])
            if abs(heading + angle) > np.pi * 0.75:
                angle = -angle
            piece = Piece("arc", radius=float(rng.uniform(30, 80)), angle=angle)
            total += piece.radius * abs(angle)
            heading += angle
        else:
            turn = int(rng.choice([1, -1, 0], p=[0.38, 0.38, 0.24]))
            if abs(heading + turn * np.pi / 2) > np.pi * 0.8:
                turn = -turn
            piece = Piece(
                "junction",
                turn=turn,
                crossing_before=bool(rng.random() < 0.5),
                crossing_after=bool(rng.random() < 0.3),
                control=str(rng.choice(controls, p=list(JUNCTION_CONTROLS.values()))),
            )
            total += 2 * (APPROACH + half_width)
            heading += turn * np.pi / 2
        pieces.append(piece)
    pieces.append(Piece("line", length=40.0))
    return pieces


def build_layout(
    rng: np.random.Generator,
    lanes: int,
    route_length: float,
    junction_p: float = 0.4,
    first_line: tuple[float, float] = (25.0, 45.0),
) -> Layout:
    """Random pieces -> paths and map, placed so every map coordinate is positive."""
    half_width = lanes * LANE_WIDTH + SHOULDER
    pieces = random_pieces(rng, route_length, half_width, junction_p, first_line)
    start = np.array([0.0, 0.0, float(rng.uniform(-np.pi, np.pi))])
    poses = _poses(pieces, start, half_width)
    corners = np.array([p[:2] for p in poses])
    shift = 100.0 - corners.min(axis=0)
    poses = [np.array([p[0] + shift[0], p[1] + shift[1], p[2]]) for p in poses]

    def path(offset: float, reverse: bool = False) -> Path:
        return build_path(pieces, poses, offset, half_width, reverse)

    centres = lane_offsets(lanes)
    layout = Layout(
        lanes=lanes,
        half_width=half_width,
        pieces=pieces,
        map=MapGeometry(),
        forward_lanes=[path(c) for c in centres],
        backward_lanes=[path(-c, reverse=True) for c in centres],
        shoulders=[path(half_width - 1.1), path(-(half_width - 1.1), reverse=True)],
        sidewalks=[path(half_width + 1.6), path(-(half_width + 1.6))],
        poses=poses,
    )
    _add_map(layout, poses)
    _add_lanes(layout, poses)
    return layout


def _road_markings(layout: Layout, spine: np.ndarray) -> None:
    """Centre road divider and dashed lane dividers along a stretch of spine."""
    layout.map.road_dividers.append(spine)
    for k in range(1, layout.lanes):
        for side in (1, -1):
            layout.map.lane_dividers.append(_offset_line(spine, side * k * LANE_WIDTH))


def _add_crossing(layout: Layout, pose: np.ndarray, x: float) -> None:
    road = layout.lanes * LANE_WIDTH
    layout.map.ped_crossings.append(_rect(pose, x - 1.75, x + 1.75, -road, road))
    centre = _to_global(np.array([[x, 0.0]]), pose)[0]
    layout.crossings.append(Crossing(centre, float(pose[2]), layout.half_width))


def _add_map(layout: Layout, poses: list[np.ndarray]) -> None:
    hw = layout.half_width
    for k, (piece, pose) in enumerate(zip(layout.pieces, poses, strict=False)):
        if piece.kind in ("line", "arc"):
            spine = _to_global(_piece_local(piece, 0.0, hw)[0][::8], pose)
            if len(spine) < 2 or np.linalg.norm(spine[-1] - spine[0]) < 1e-6:
                continue
            left, right = _offset_line(spine, -hw), _offset_line(spine, hw)
            layout.map.drivable_polygons.append(np.concatenate([right, left[::-1]]))
            _road_markings(layout, spine)
            if piece.crossing_before:
                _add_crossing(layout, pose, piece.length / 2)
            continue
        cx = APPROACH + hw
        layout.map.drivable_polygons.append(_rect(pose, 0.0, 2 * cx, -hw, hw))  # approach + square
        _road_markings(layout, _to_global(_line(np.zeros(2), np.array([APPROACH, 0.0])), pose))
        if piece.crossing_before:
            _add_crossing(layout, pose, APPROACH - 2.25)
        centre = np.array([cx, 0.0])
        for turn, ang in ((0, 0.0), (1, np.pi / 2), (-1, -np.pi / 2)):
            arm_pose = np.concatenate([_to_global(centre[None], pose)[0], [pose[2] + ang]])
            length = APPROACH if turn == piece.turn else STUB
            if turn == 0 and has_oncoming_arm(piece):
                length = ONCOMING_ARM
            layout.map.drivable_polygons.append(_rect(arm_pose, hw, hw + length, -hw, hw))
            arm = _to_global(_line(np.array([hw, 0.0]), np.array([hw + length, 0.0])), arm_pose)
            _road_markings(layout, arm)
            if turn == piece.turn and piece.crossing_after:
                _add_crossing(layout, arm_pose, hw + 2.25)
        # through traffic on the crossroad, both directions, every lane
        side_pose = np.concatenate([_to_global(centre[None], pose)[0], [pose[2] + np.pi / 2]])
        left_len = APPROACH if piece.turn == 1 else STUB
        right_len = APPROACH if piece.turn == -1 else STUB
        for o in lane_offsets(layout.lanes):
            lo, hi = -(hw + right_len), hw + left_len
            for a, b in (([lo, -o], [hi, -o]), ([hi, o], [lo, o])):
                line = _line(np.array(a), np.array(b))
                layout.cross_lanes.append(resample(_to_global(line, side_pose)))
                layout.cross_lane_piece.append(k)
                yaw = 0.0 if b[0] > a[0] else np.pi
                lane = [arclines.straight(_global_pose((*a, yaw), side_pose), hi - lo)]
                layout.map.lanes.append(LaneGeometry(lane, _lane_polygon(lane)))
