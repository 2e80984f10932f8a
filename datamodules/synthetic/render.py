"""Camera images of a scene by ray casting: textured ground plane, shaded 3D boxes, sky.

Every pixel's ray (from the rig's intrinsics and extrinsics) is intersected with the ground
plane ``z = 0``, where a raster of the scene's map supplies the colour (asphalt, lane markings,
zebra crossings, sidewalk, grass), and with every annotated box by the slab method, so depth and
occlusion are exact and an object's image position and size follow from its box and the camera.
Rays that hit nothing see the sky. Pixels are supersampled and averaged to soften edges.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw
from scipy.ndimage import minimum_filter

from datamodules.rotations import yaw_matrix
from datamodules.synthetic.rig import SensorCalibration, camera_rig
from datamodules.synthetic.scene_types import AgentState, Frame, MapGeometry, Prop, SceneLog

TEXTURE_RESOLUTION = 0.15  # metres per texel
TEXTURE_MARGIN = 40.0
MAX_GROUND_DISTANCE = 250.0
NEAR_PLANE = 0.05
# the 12 edges of a box, as index pairs into corners ordered by (sx, sy, sz) in {-1, 1}^3
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])

GRASS = np.array([88, 118, 62], dtype=np.float32)
SIDEWALK = np.array([168, 164, 156], dtype=np.float32)
ASPHALT = np.array([78, 78, 82], dtype=np.float32)
WHITE = np.array([236, 236, 230], dtype=np.float32)
YELLOW = np.array([226, 190, 60], dtype=np.float32)

# class -> candidate body colours (one is picked per instance, then jittered)
PALETTES: dict[str, list[tuple[int, int, int]]] = {
    "vehicle.car": [
        (180, 30, 30),
        (30, 60, 160),
        (220, 220, 220),
        (150, 155, 160),
        (35, 35, 40),
        (40, 110, 70),
        (200, 170, 40),
    ],
    "vehicle.truck": [(230, 120, 30), (240, 240, 235), (60, 90, 140)],
    "vehicle.bus.rigid": [(240, 200, 30), (200, 50, 40)],
    "vehicle.bus.bendy": [(240, 200, 30), (200, 50, 40)],
    "vehicle.trailer": [(205, 205, 200), (120, 120, 125)],
    "vehicle.construction": [(250, 170, 20)],
    "human.pedestrian.adult": [
        (200, 60, 60),
        (60, 130, 200),
        (230, 200, 80),
        (90, 160, 90),
        (240, 240, 240),
        (120, 70, 150),
    ],
    "vehicle.motorcycle": [(20, 20, 20), (170, 20, 30)],
    "vehicle.bicycle": [(20, 170, 180), (230, 90, 160)],
    "movable_object.trafficcone": [(255, 110, 10)],
    "movable_object.barrier": [(215, 35, 35)],
}
DEFAULT_PALETTE = [(200, 0, 200)]
# lamps are emissive: their colour does not depend on the sun (lit) or is a dim glass (unlit)
LAMP_LIT: dict[str, tuple[int, int, int]] = {
    "red": (255, 40, 30),
    "yellow": (255, 200, 20),
    "green": (40, 255, 110),
    "brake": (255, 35, 30),
}
LAMP_UNLIT: dict[str, tuple[int, int, int]] = {
    "red": (70, 22, 22),
    "yellow": (70, 58, 18),
    "green": (18, 60, 30),
    "brake": (115, 25, 25),
}
# signal head face: lamp -> (z range as a share of the head's height), |y| within 0.4 width
SIGNAL_LAMPS: dict[str, tuple[float, float]] = {
    "red": (0.68, 0.95),
    "yellow": (0.37, 0.63),
    "green": (0.05, 0.32),
}
BRAKE_LAMP_Z = (0.3, 0.6)  # share of the vehicle's height
NO_BRAKE_LAMPS = ("vehicle.bicycle", "vehicle.trailer")
WINDOWED = (
    "vehicle.car",
    "vehicle.bus.rigid",
    "vehicle.bus.bendy",
    "vehicle.truck",
    "vehicle.construction",
)


@dataclass(frozen=True)
class Lighting:
    """Scene-wide illumination."""

    sun: np.ndarray  # unit vector towards the sun, global frame
    ambient: float
    exposure: float
    sky_top: np.ndarray
    sky_horizon: np.ndarray


def random_lighting(rng: np.random.Generator) -> Lighting:
    elevation, azimuth = rng.uniform(np.deg2rad(20), np.deg2rad(70)), rng.uniform(-np.pi, np.pi)
    overcast = rng.uniform(0.0, 1.0)
    sun = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    clear_top, grey = np.array([70, 120, 200]), np.array([165, 170, 178])
    return Lighting(
        sun=sun,
        ambient=float(0.35 + 0.3 * overcast),
        exposure=float(rng.uniform(0.85, 1.1)),
        sky_top=(clear_top * (1 - overcast) + grey * overcast).astype(np.float32),
        sky_horizon=np.array([200, 210, 220], dtype=np.float32),
    )


DEFAULT_LIGHTING = Lighting(
    sun=np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93]),
    ambient=0.45,
    exposure=1.0,
    sky_top=np.array([70, 120, 200], dtype=np.float32),
    sky_horizon=np.array([200, 210, 220], dtype=np.float32),
)


@dataclass
class GroundTexture:
    """Colour raster of the ground: texel (row, col) covers x = x0 + col*res, y = y0 + row*res."""

    rgb: np.ndarray  # float32 [H, W, 3]
    x0: float
    y0: float
    resolution: float

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = np.floor((x - self.x0) / self.resolution).astype(np.int64)
        row = np.floor((y - self.y0) / self.resolution).astype(np.int64)
        h, w = self.rgb.shape[:2]
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.broadcast_to(GRASS, (*x.shape, 3)).copy()
        out[inside] = self.rgb[row[inside], col[inside]]
        return out


def _dashes(line: np.ndarray, on: float, off: float) -> list[np.ndarray]:
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    out = []
    for start in np.arange(0.0, s[-1], on + off):
        grid = np.linspace(start, min(start + on, s[-1]), 4)
        out.append(
            np.stack([np.interp(grid, s, line[:, 0]), np.interp(grid, s, line[:, 1])], axis=1)
        )
    return out


def _offset(line: np.ndarray, d: float) -> np.ndarray:
    t = np.gradient(line, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return line + d * np.stack([t[:, 1], -t[:, 0]], axis=1)


def ground_texture(
    geometry: MapGeometry, rng: np.random.Generator, resolution: float = TEXTURE_RESOLUTION
) -> GroundTexture:
    """Rasterise the map: grass, 3 m sidewalks around the drivable area, asphalt with an edge
    line, dashed white lane dividers, double yellow road dividers and zebra crossings."""
    shapes = [*geometry.drivable_polygons, *geometry.ped_crossings]
    if not shapes:
        return GroundTexture(np.broadcast_to(GRASS, (2, 2, 3)).copy(), 0.0, 0.0, resolution)
    pts = np.concatenate(shapes)
    x0, y0 = pts.min(axis=0) - TEXTURE_MARGIN
    x1, y1 = pts.max(axis=0) + TEXTURE_MARGIN
    size = (int((x1 - x0) / resolution) + 1, int((y1 - y0) / resolution) + 1)

    def px(p: np.ndarray) -> list[tuple[float, float]]:
        q = (p - (x0, y0)) / resolution
        return [tuple(v) for v in q]

    def width(m: float) -> int:
        return max(1, round(m / resolution))

    road = Image.new("L", size, 0)
    side = Image.new("L", size, 0)
    draw_road, draw_side = ImageDraw.Draw(road), ImageDraw.Draw(side)
    for poly in geometry.drivable_polygons:
        draw_road.polygon(px(poly), fill=255)
        draw_side.line([*px(poly), px(poly)[0]], fill=255, width=width(6.0), joint="curve")
    road_u8 = np.asarray(road)
    road_a = road_u8 > 0
    inner = minimum_filter(road_u8, size=2 * width(0.3) + 1) > 0
    inner2 = minimum_filter(road_u8, size=2 * width(0.5) + 1) > 0
    marks = Image.new("L", size, 0)  # 1 = white, 2 = yellow
    draw_marks = ImageDraw.Draw(marks)
    for line in geometry.lane_dividers:
        for dash in _dashes(line, 3.0, 6.0):
            draw_marks.line(px(dash), fill=1, width=width(0.2))
    for line in geometry.road_dividers:
        for d in (-0.18, 0.18):
            draw_marks.line(px(_offset(line, d)), fill=2, width=width(0.14))
    for stop_line in geometry.stop_lines:
        draw_marks.line(px(np.asarray(stop_line.points)), fill=1, width=width(0.5))
    for crossing in geometry.ped_crossings:
        edges = np.roll(crossing, -1, axis=0) - crossing
        k = int(np.argmax(np.linalg.norm(edges, axis=1)))
        a, u = crossing[k], edges[k]
        v = crossing[(k + 3) % len(crossing)] - a  # the other side of the corner at `a`
        n = int(np.linalg.norm(u) / 1.0)
        for i in range(n):
            s0, s1 = i / n, (i + 0.5) / n
            stripe = np.array([a + s0 * u, a + s1 * u, a + s1 * u + v, a + s0 * u + v])
            draw_marks.polygon(px(stripe), fill=1)

    h, w = size[1], size[0]
    noise = rng.standard_normal(size=(h, w, 1), dtype=np.float32)
    coarse = rng.normal(0.0, 5.0, size=(h // 40 + 2, w // 40 + 2)).astype(np.float32)
    patches = np.asarray(Image.fromarray(coarse).resize((w + 80, h + 80), Image.BILINEAR))
    patches = patches[40 : 40 + h, 40 : 40 + w, None]  # smooth stains, a few metres across
    rgb = GRASS + 10.0 * noise + 2.0 * patches
    side_a = (np.asarray(side) > 0) & ~road_a
    rgb[side_a] = SIDEWALK + 4.0 * noise[side_a]
    rgb[road_a] = (ASPHALT + 4.0 * noise + patches)[road_a]
    rgb[inner & ~inner2] = WHITE
    m = np.asarray(marks)
    rgb[(m == 1) & road_a] = WHITE
    rgb[(m == 2) & road_a] = YELLOW
    return GroundTexture(np.clip(rgb, 0, 255), float(x0), float(y0), resolution)


def body_colour(agent: AgentState) -> np.ndarray:
    """The instance's body colour: its class palette, picked and shaded by its id."""
    rng = np.random.default_rng(zlib.crc32(agent.instance_id.encode()))
    palette = PALETTES.get(agent.category, DEFAULT_PALETTE)
    body = np.array(palette[int(rng.integers(len(palette)))], dtype=np.float32)
    return np.clip(body * rng.uniform(0.85, 1.1), 0, 255)


def _box_colours(
    agent: AgentState, body: np.ndarray, local: np.ndarray, axis: np.ndarray
) -> np.ndarray:
    """Albedo of hit points ``local`` (box frame, z from the ground) on faces ``axis``."""
    w, length, h = agent.size
    z = local[:, 2] / h
    out = np.broadcast_to(body, (len(local), 3)).copy()
    side = axis != 2
    dark = np.array([30, 32, 38], dtype=np.float32)
    if agent.category in WINDOWED:
        lo, hi = (0.45, 0.85) if "bus" in agent.category else (0.58, 0.88)
        window = side & (z > lo) & (z < hi)
        if agent.category in ("vehicle.truck", "vehicle.construction"):
            window &= local[:, 0] > length * 0.25  # cab at the front only
        out[window] = (60, 75, 95)
        out[side & (z < 0.16)] = dark  # wheels and shadowed sill
    elif agent.category.startswith("human"):
        out[z > 0.86] = (225, 180, 150)  # head
        out[z < 0.48] = (40, 45, 70)  # legs
    elif agent.category == "movable_object.trafficcone":
        out[(z > 0.55) & (z < 0.72)] = WHITE
    elif agent.category == "movable_object.barrier":
        stripe = np.floor((local[:, 0] + length / 2) / 0.5) % 2 == 0
        out[stripe & side] = WHITE
    elif agent.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        out[z > 0.62] = (50, 60, 120)  # rider
        out[z < 0.35] = dark
    return out


def _agent_paint(agent: AgentState, body: np.ndarray):
    """The agent's surface: body, windows and wheels, and its brake lamps on the rear face."""

    def paint(local: np.ndarray, axis: np.ndarray, normal: np.ndarray):
        albedo = _box_colours(agent, body, local, axis)
        emissive = np.zeros(len(local), dtype=bool)
        if agent.category.startswith("vehicle") and agent.category not in NO_BRAKE_LAMPS:
            w, _, h = agent.size
            z = local[:, 2] / h
            y = np.abs(local[:, 1]) / w
            lamp = (normal[:, 0] < -0.5) & (z > BRAKE_LAMP_Z[0]) & (z < BRAKE_LAMP_Z[1])
            lamp &= y > 0.18
            key = "brake"
            if agent.brake_lights:
                albedo[lamp], emissive = LAMP_LIT[key], lamp
            else:
                albedo[lamp] = LAMP_UNLIT[key]
        return albedo, emissive

    return paint


def _prop_paint(prop: Prop):
    """A pole, a signal head with its lit lamp, or a stop sign; faces look along +x."""

    def paint(local: np.ndarray, axis: np.ndarray, normal: np.ndarray):
        w, _, h = prop.size
        z = local[:, 2] / h
        y = np.abs(local[:, 1]) / w
        face = normal[:, 0] > 0.5
        emissive = np.zeros(len(local), dtype=bool)
        if prop.kind == "signal_head":
            albedo = np.broadcast_to(np.float32([28, 28, 30]), (len(local), 3)).copy()
            for colour, (lo, hi) in SIGNAL_LAMPS.items():
                lamp = face & (z > lo) & (z < hi) & (y < 0.4)
                lit = colour == prop.state
                albedo[lamp] = LAMP_LIT[colour] if lit else LAMP_UNLIT[colour]
                if lit:
                    emissive |= lamp
            return albedo, emissive
        if prop.kind == "stop_sign":
            albedo = np.broadcast_to(np.float32([150, 150, 155]), (len(local), 3)).copy()
            albedo[face] = (205, 25, 30)
            albedo[face & (z > 0.4) & (z < 0.6) & (y < 0.38)] = WHITE
            return albedo, emissive
        return np.broadcast_to(np.float32([95, 97, 102]), (len(local), 3)).copy(), emissive

    return paint


class Renderer:
    """Renders frames of one scene for a fixed rig; ray directions are computed once."""

    def __init__(
        self,
        image_size: tuple[int, int],
        texture: GroundTexture,
        lighting: Lighting = DEFAULT_LIGHTING,
        supersample: int = 2,
    ) -> None:
        self.rig: list[SensorCalibration] = camera_rig(image_size)
        self.width, self.height = image_size
        self.ss = supersample
        self.texture, self.lighting = texture, lighting
        k = supersample
        u = (np.arange(self.width * k) + 0.5) / k - 0.5
        v = (np.arange(self.height * k) + 0.5) / k - 0.5
        uu, vv = np.meshgrid(u, v)
        self.rays = []  # per camera: ego-frame directions [Hs, Ws, 3], origin [3], cam -> ego
        pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        for cam in self.rig:
            d_ego = pix @ np.linalg.inv(cam.intrinsic).T @ cam.rotation_matrix.T
            d_ego /= np.linalg.norm(d_ego, axis=-1, keepdims=True)
            self.rays.append((d_ego, np.array(cam.translation), cam.rotation_matrix))
        # the sky only depends on a ray's elevation, which the ego's yaw does not change
        self.skies = []
        for d_ego, _, _ in self.rays:
            up = np.clip(d_ego[..., 2], 0.0, 1.0)[..., None] ** 0.6
            self.skies.append(
                (lighting.sky_horizon * (1 - up) + lighting.sky_top * up).astype(np.float32)
            )

    def render(self, frame: Frame) -> dict[str, np.ndarray]:
        """The six camera images of ``frame`` (uint8 RGB, ``CAMERA_NAMES`` keys)."""
        rot = yaw_matrix(frame.ego_yaw)
        ego_t = np.asarray(frame.ego_translation, dtype=np.float64)
        boxes = [
            _Box(a.center, a.size, a.yaw, _agent_paint(a, body_colour(a))) for a in frame.agents
        ]
        boxes += [_Box(p.center, p.size, p.yaw, _prop_paint(p)) for p in frame.props]
        images = {}
        for cam, (d_ego, t_cam, r_cam), sky in zip(self.rig, self.rays, self.skies, strict=True):
            origin = ego_t + rot @ t_cam
            dirs = d_ego @ rot.T
            img, zbuf = self._ground(origin, dirs, sky)
            world_to_cam = rot @ r_cam  # row vectors: p_cam = (p - origin) @ world_to_cam
            for box in boxes:
                self._draw_box(box, cam, (origin, world_to_cam), dirs, img, zbuf)
            k = self.ss
            img = img.reshape(self.height, k, self.width, k, 3).mean(axis=(1, 3))
            images[cam.channel] = np.clip(img * self.lighting.exposure + 0.5, 0, 255).astype(
                np.uint8
            )
        return images

    def _ground(
        self, origin: np.ndarray, dirs: np.ndarray, sky: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sky and textured ground colours, and the ground depth as the initial z-buffer."""
        lt = self.lighting
        dz = dirs[..., 2]
        ground = dz < -1e-6
        t = np.where(ground, -origin[2] / np.where(ground, dz, -1.0), np.inf)
        near = t < MAX_GROUND_DISTANCE
        img = sky.copy()
        tn = t[near]
        hit = origin[:2] + tn[:, None] * dirs[near][:, :2]
        colour = self.texture.lookup(hit[:, 0], hit[:, 1])
        shade = lt.ambient + (1 - lt.ambient) * max(lt.sun[2], 0.0)
        haze = (1 - np.exp(-tn / 180.0))[:, None]
        img[near] = colour * shade * (1 - haze) + lt.sky_horizon * haze
        return img, np.where(near, t, np.inf)

    def _draw_box(self, box: _Box, cam: SensorCalibration, pose, dirs, img, zbuf) -> None:
        origin, world_to_cam = pose
        centre_cam = (box.centre - origin) @ world_to_cam
        if centre_cam[2] + box.radius < NEAR_PLANE:
            return  # entirely behind the camera
        pts = _clip_to_front((box.corners - origin) @ world_to_cam, NEAR_PLANE)
        if len(pts) == 0:
            return
        hs, ws = dirs.shape[:2]
        uv = pts @ cam.intrinsic.T
        uv = uv[:, :2] / uv[:, 2:]
        k = self.ss
        c0 = max(int(np.floor((uv[:, 0].min() + 0.5) * k)) - 1, 0)
        c1 = min(int(np.ceil((uv[:, 0].max() + 0.5) * k)) + 1, ws)
        r0 = max(int(np.floor((uv[:, 1].min() + 0.5) * k)) - 1, 0)
        r1 = min(int(np.ceil((uv[:, 1].max() + 0.5) * k)) + 1, hs)
        if c0 >= c1 or r0 >= r1:
            return
        d = dirs[r0:r1, c0:c1].reshape(-1, 3) @ box.rotation  # box frame
        o = (origin - box.centre) @ box.rotation
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1, t2 = (-box.half - o) * inv, (box.half - o) * inv
        t_lo, t_hi = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = np.maximum(np.maximum(t_lo[:, 0], t_lo[:, 1]), t_lo[:, 2])
        t_far = np.minimum(np.minimum(t_hi[:, 0], t_hi[:, 1]), t_hi[:, 2])
        sub_z = zbuf[r0:r1, c0:c1].reshape(-1)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < sub_z)
        if not hit.any():
            return
        idx = np.flatnonzero(hit)
        axis = t_lo[idx].argmax(axis=1)
        normal_local = np.zeros((len(idx), 3))
        normal_local[np.arange(len(idx)), axis] = -np.sign(d[idx, axis])
        local = o + t_near[idx, None] * d[idx]
        local[:, 2] += box.half[2]
        albedo, emissive = box.paint(local, axis, normal_local)
        lt = self.lighting
        diffuse = np.clip((normal_local @ box.rotation.T) @ lt.sun, 0.0, 1.0)
        shade = (lt.ambient + (1 - lt.ambient) * diffuse)[:, None]
        colour = np.where(emissive[:, None], albedo, albedo * shade)
        sub_img = img[r0:r1, c0:c1].reshape(-1, 3)
        sub_img[idx] = colour
        sub_z[idx] = t_near[idx]
        img[r0:r1, c0:c1] = sub_img.reshape(r1 - r0, c1 - c0, 3)
        zbuf[r0:r1, c0:c1] = sub_z.reshape(r1 - r0, c1 - c0)


def _clip_to_front(pts: np.ndarray, near: float) -> np.ndarray:
    """Corners in front of the near plane plus the points where box edges cross it: their
    projections bound the visible part of the box."""
    front = pts[pts[:, 2] > near]
    a, b = pts[_EDGES[:, 0]], pts[_EDGES[:, 1]]
    crosses = (a[:, 2] > near) != (b[:, 2] > near)
    f = (near - a[crosses, 2]) / (b[crosses, 2] - a[crosses, 2])
    cut = a[crosses] + f[:, None] * (b[crosses] - a[crosses])
    cut[:, 2] = near
    return np.concatenate([front, cut])


class _Box:
    """A box in the global frame, prepared for ray tests; ``paint(local, axis, normal)`` gives
    the albedo of hit points (box frame, z from the bottom) and which of them glow."""

    def __init__(
        self,
        centre: tuple[float, float, float],
        size: tuple[float, float, float],
        yaw: float,
        paint: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    ) -> None:
        w, length, h = size
        self.paint = paint
        self.centre = np.asarray(centre, dtype=np.float64)
        self.rotation = yaw_matrix(yaw)
        self.half = np.array([length / 2, w / 2, h / 2])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        self.corners = self.centre + (signs * self.half) @ self.rotation.T
        self.radius = float(np.linalg.norm(self.half))


def render_scene(scene: SceneLog, image_size: tuple[int, int], rng: np.random.Generator) -> None:
    """Fill ``frame.images`` for every frame of ``scene`` (six cameras, uint8 RGB)."""
    texture = ground_texture(scene.map, rng)
    renderer = Renderer(image_size, texture, random_lighting(rng))
    for frame in scene.frames:
        frame.images = renderer.render(frame)
