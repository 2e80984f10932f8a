"""An animated GIF of one closed-loop run: the BEV with the plan and the road users, the front
camera, and the infractions as they happen (one frame per keyframe, 2 Hz, played in real time).

The BEV is centred on the ego, forward up, ``VIEW_M`` metres across: the drivable area and the
zebra crossings, the route (thin), the stop lines in the colour their light shows (stop signs
white), every road user as its box (vehicles blue, pedestrians orange, static objects grey), the
ego green and the plan it follows as cyan dots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw

from datamodules.synthetic.collisions import box_corners

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.route_setup import Route
    from ma2t_pl.closed_loop.simulator import KeyframeRecord

VIEW_M = 70.0
BEV_PX = 360
CAMERA_WIDTH = 480
KIND_COLOURS = {0: (70, 130, 230), 1: (250, 150, 40), 2: (150, 150, 150)}
LIGHT_COLOURS = {
    "red": (230, 40, 40),
    "yellow": (240, 200, 40),
    "green": (40, 210, 90),
    "stop": (240, 240, 240),
}


class _View:
    """World x, y -> BEV pixels around the ego, its heading pointing up."""

    def __init__(self, centre: np.ndarray, yaw: float) -> None:
        self.centre, self.c, self.s = centre, math.cos(yaw), math.sin(yaw)
        self.scale = BEV_PX / VIEW_M

    def __call__(self, points: np.ndarray) -> list[tuple[float, float]]:
        d = np.asarray(points, dtype=np.float64).reshape(-1, 2) - self.centre
        fwd = d[:, 0] * self.c + d[:, 1] * self.s
        left = -d[:, 0] * self.s + d[:, 1] * self.c
        u = BEV_PX / 2 - left * self.scale
        v = BEV_PX / 2 - fwd * self.scale
        return list(zip(u.tolist(), v.tolist(), strict=True))


def bev_image(route: Route, record: KeyframeRecord) -> Image.Image:
    img = Image.new("RGB", (BEV_PX, BEV_PX), (28, 60, 30))
    draw = ImageDraw.Draw(img)
    view = _View(record.centre, record.yaw)
    geometry = route.setup.layout.map
    near = VIEW_M
    for poly in geometry.drivable_polygons:
        if np.min(np.linalg.norm(poly - record.centre, axis=1)) < 2 * near:
            draw.polygon(view(poly), fill=(70, 70, 76))
    for poly in geometry.ped_crossings:
        draw.polygon(view(poly), fill=(150, 150, 160))
    draw.line(view(route.points), fill=(120, 170, 230), width=1)
    for points, state in record.lights:
        draw.line(view(points), fill=LIGHT_COLOURS.get(state, (255, 255, 255)), width=3)
    if len(record.actors):
        a = record.actors
        corners = box_corners(a[:, :2], a[:, 2], a[:, 3], a[:, 4])
        for box, kind in zip(corners, a[:, 5].astype(int), strict=True):
            draw.polygon(view(box), fill=KIND_COLOURS.get(int(kind), (200, 0, 200)))
    ego = box_corners(
        record.centre[None], np.array([record.yaw]), np.array([1.85]), np.array([4.084])
    )
    draw.polygon(view(ego[0]), fill=(60, 220, 90), outline=(255, 255, 255))
    for u, v in view(record.plan_world):
        draw.ellipse([u - 2.5, v - 2.5, u + 2.5, v + 2.5], fill=(40, 240, 240))
    return img


def frame_image(route: Route, record: KeyframeRecord, title: str) -> Image.Image:
    bev = bev_image(route, record)
    cam_h = 0
    front = None
    if record.front is not None:
        h, w = record.front.shape[:2]
        cam_h = round(CAMERA_WIDTH * h / w)
        front = Image.fromarray(record.front).resize((CAMERA_WIDTH, cam_h), Image.BILINEAR)
    out = Image.new("RGB", (BEV_PX + CAMERA_WIDTH, BEV_PX), (15, 15, 18))
    out.paste(bev, (0, 0))
    if front is not None:
        out.paste(front, (BEV_PX, 0))
    draw = ImageDraw.Draw(out)
    lines = [title, f"t = {record.time:5.1f} s   speed {record.speed:4.1f} m/s"]
    lines += record.infractions[-6:] or ["no infraction"]
    for k, line in enumerate(lines):
        colour = (255, 90, 80) if k >= 2 and record.infractions else (230, 230, 230)
        draw.text((BEV_PX + 8, cam_h + 8 + 16 * k), line, fill=colour)
    return out


def write_gif(route: Route, records: Sequence[KeyframeRecord], path: Path, title: str) -> Path:
    """The run as an animated GIF at ``path`` (one frame per keyframe, 500 ms each)."""
    if not records:
        raise ValueError("no keyframes to animate")
    frames = [frame_image(route, r, title) for r in records]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=500, loop=0)
    return path
