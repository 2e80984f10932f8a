"""Camera images of a scene by ray casting: textured ground plane, shaded 3D boxes, sky.

Every pixel's ray (from the rig's intrinsics and extrinsics) is intersected with the ground
plane ``z = 0``, where a raster of the scene's map supplies the colour (asphalt, lane markings,
zebra crossings, sidewalk, grass), and with every annotated box by the slab method, so depth and
occlusion are exact and an object's image position and size follow from its box and the camera.
Boxes whose bounding sphere lies outside a camera's view are skipped for that camera, and
where a ray meets the ground is computed once per camera, as it depends on its elevation only.
Rays that hit nothing see the sky. Pixels are supersampled and averaged to soften edges. The
ground texture is :mod:`~datamodules.synthetic.ground`'s, the boxes' surfaces
:mod:`~datamodules.synthetic.paint`'s.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from datamodules.rotations import yaw_matrix
from datamodules.synthetic.ground import GroundTexture, ground_texture
from datamodules.synthetic.paint import agent_paint, body_colour, prop_paint
from datamodules.synthetic.rig import SensorCalibration, camera_rig
from datamodules.synthetic.scene_types import Frame, MapGeometry, SceneLog

MAX_GROUND_DISTANCE = 250.0
NEAR_PLANE = 0.05
# the 12 edges of a box, as index pairs into corners ordered by (sx, sy, sz) in {-1, 1}^3
_CORNER_SIGNS = np.array([(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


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
        self.frustums = [_frustum_normals(cam) for cam in self.rig]
        # per camera: the ground rays of the last camera height seen (see _ground_rays)
        self._ground_cache: list[_GroundRays | None] = [None] * len(self.rig)
        self._bodies: dict[tuple[str, str], np.ndarray] = {}  # (instance, class) -> colour

    def render(self, frame: Frame) -> dict[str, np.ndarray]:
        """The six camera images of ``frame`` (uint8 RGB, ``CAMERA_NAMES`` keys)."""
        rot = yaw_matrix(frame.ego_yaw)
        ego_t = np.asarray(frame.ego_translation, dtype=np.float64)
        boxes = _FrameBoxes(frame, self._bodies)
        images = {}
        for i, (cam, (d_ego, t_cam, r_cam)) in enumerate(zip(self.rig, self.rays, strict=True)):
            origin = ego_t + rot @ t_cam
            dirs = d_ego @ rot.T
            img, zbuf = self._ground(i, origin, dirs)
            world_to_cam = rot @ r_cam  # row vectors: p_cam = (p - origin) @ world_to_cam
            for j in boxes.in_view(origin, world_to_cam, self.frustums[i]):
                self._draw_box(boxes.box(j), cam, (origin, world_to_cam), dirs, img, zbuf)
            img = _downsample(img, self.ss)
            images[cam.channel] = np.clip(img * self.lighting.exposure + 0.5, 0, 255).astype(
                np.uint8
            )
        return images

    def _ground_rays(self, camera: int, height: float) -> _GroundRays:
        """Camera ``camera``'s ground rays at origin height ``height``, computed once: where a ray
        meets the ground depends on its elevation and the height only, which the ego's yaw and
        position do not change."""
        cached = self._ground_cache[camera]
        if cached is None or cached.height != height:
            cached = _GroundRays.of(self.rays[camera][0], height, self.lighting)
            self._ground_cache[camera] = cached
        return cached

    def _ground(
        self, camera: int, origin: np.ndarray, dirs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sky and textured ground colours, and the ground depth as the initial z-buffer."""
        lt = self.lighting
        rays = self._ground_rays(camera, float(origin[2]))
        img = self.skies[camera].copy()
        d = dirs.reshape(-1, 3)[rays.index]
        x, y = origin[0] + rays.t * d[:, 0], origin[1] + rays.t * d[:, 1]
        colour = self.texture.lookup(x, y)
        shade = lt.ambient + (1 - lt.ambient) * max(lt.sun[2], 0.0)
        img.reshape(-1, 3)[rays.index] = colour * shade * rays.clear + rays.haze_colour
        return img, rays.depth.copy()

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
        # one row per box axis: numpy broadcasts a trailing axis of 3 slowly
        d_rows = np.ascontiguousarray(d.T)
        inv = 1.0 / np.where(np.abs(d_rows) < 1e-12, 1e-12, d_rows)
        t1, t2 = (-box.half - o)[:, None] * inv, (box.half - o)[:, None] * inv
        t_lo, t_hi = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = np.maximum(np.maximum(t_lo[0], t_lo[1]), t_lo[2])
        t_far = np.minimum(np.minimum(t_hi[0], t_hi[1]), t_hi[2])
        width = c1 - c0
        rows, cols = np.divmod(np.arange(len(t_near)), width)
        pixel = (rows + r0) * ws + (cols + c0)  # flat supersample index
        depth = zbuf.reshape(-1)
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < depth[pixel])
        if not hit.any():
            return
        idx = np.flatnonzero(hit)
        axis = t_lo[:, idx].argmax(axis=0)
        normal_local = np.zeros((len(idx), 3))
        normal_local[np.arange(len(idx)), axis] = -np.sign(d[idx, axis])
        t_hit = t_near[idx]
        local = o[:, None] + t_hit * d_rows[:, idx]
        local[2] += box.half[2]
        albedo, emissive = box.paint(local.T, axis, normal_local)
        lt = self.lighting
        diffuse = np.clip((normal_local @ box.rotation.T) @ lt.sun, 0.0, 1.0)
        shade = lt.ambient + (1 - lt.ambient) * diffuse
        albedo = np.ascontiguousarray(albedo.T)
        colour = np.where(emissive, albedo, albedo * shade)
        img.reshape(-1, 3)[pixel[idx]] = colour.T
        depth[pixel[idx]] = t_hit


def _downsample(img: np.ndarray, k: int) -> np.ndarray:
    """The mean of each ``k`` x ``k`` block of supersamples, summed in the order
    ``ndarray.mean`` sums them so that the pixels are the same, without its strided reduction."""
    total = img[0::k, 0::k].copy()
    for i in range(k):
        for j in range(k):
            if i or j:
                total += img[i::k, j::k]
    return total / (k * k)


def _frustum_normals(cam: SensorCalibration) -> np.ndarray:
    """Inward unit normals [4, 3] (camera frame) of the planes through the camera centre that
    bound its rays, one pixel outside the image on each side."""
    fx, fy = cam.intrinsic[0, 0], cam.intrinsic[1, 1]
    cx, cy = cam.intrinsic[0, 2], cam.intrinsic[1, 2]
    u0, u1, v0, v1 = -1.0, cam.width, -1.0, cam.height
    normals = np.array(
        [[fx, 0.0, cx - u0], [-fx, 0.0, u1 - cx], [0.0, fy, cy - v0], [0.0, -fy, v1 - cy]]
    )
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


@dataclass(frozen=True)
class _GroundRays:
    """The supersamples of one camera whose rays meet the ground within
    ``MAX_GROUND_DISTANCE``, for a camera origin at ``height``: flat pixel ``index``, ray
    parameter ``t`` at the hit, the haze's ``clear`` share [n, 3] and ``haze_colour`` [n, 3], and
    the ground ``depth`` of every supersample (inf elsewhere)."""

    height: float
    index: np.ndarray
    t: np.ndarray
    clear: np.ndarray
    haze_colour: np.ndarray
    depth: np.ndarray

    @classmethod
    def of(cls, d_ego: np.ndarray, height: float, lighting: Lighting) -> _GroundRays:
        # a yaw leaves a ray's z component as it is, so ego-frame directions give the world t
        dz = d_ego[..., 2]
        ground = dz < -1e-6
        t = np.where(ground, -height / np.where(ground, dz, -1.0), np.inf)
        near = t < MAX_GROUND_DISTANCE
        tn = t[near]
        haze = (1 - np.exp(-tn / 180.0))[:, None]
        # stored [n, 3]: numpy broadcasts a trailing axis of 1 or 3 slowly
        return cls(
            height,
            np.flatnonzero(near),
            tn,
            np.repeat(1 - haze, 3, axis=1),
            lighting.sky_horizon * haze,
            np.where(near, t, np.inf),
        )


class _FrameBoxes:
    """The agents' and props' boxes of one frame: their bounding spheres for culling, and each
    :class:`_Box` (with its paint) made on first use, so boxes no camera sees cost little."""

    def __init__(self, frame: Frame, bodies: dict[tuple[str, str], np.ndarray]) -> None:
        self.bodies = bodies  # body colours by (instance, class), kept across frames
        self.objects = [*frame.agents, *frame.props]
        self.n_agents = len(frame.agents)
        self.centres = np.array([o.center for o in self.objects], dtype=np.float64).reshape(-1, 3)
        sizes = np.array([o.size for o in self.objects], dtype=np.float64).reshape(-1, 3)
        # enlarged a little so that rounding never culls a box that reaches into the view
        self.radii = np.linalg.norm(sizes / 2, axis=1) * (1 + 1e-9) + 1e-6
        self._boxes: list[_Box | None] = [None] * len(self.objects)

    def in_view(
        self, origin: np.ndarray, world_to_cam: np.ndarray, normals: np.ndarray
    ) -> np.ndarray:
        """Indices, in drawing order, of the boxes whose sphere reaches in front of the camera
        and inside all four planes of its view: the others cannot meet any of its rays."""
        centre_cam = (self.centres - origin) @ world_to_cam
        inside = (centre_cam @ normals.T > -self.radii[:, None]).all(axis=1)
        return np.flatnonzero(inside & (centre_cam[:, 2] > -self.radii))

    def box(self, i: int) -> _Box:
        if self._boxes[i] is None:
            o = self.objects[i]
            if i < self.n_agents:
                key = (o.instance_id, o.category)
                if key not in self.bodies:
                    self.bodies[key] = body_colour(o)
                paint = agent_paint(o, self.bodies[key])
            else:
                paint = prop_paint(o)
            self._boxes[i] = _Box(o.center, o.size, o.yaw, paint)
        return self._boxes[i]


def _clip_to_front(pts: np.ndarray, near: float) -> np.ndarray:
    """Corners in front of the near plane plus the points where box edges cross it: their
    projections bound the visible part of the box."""
    in_front = pts[:, 2] > near
    if in_front.all():
        return pts  # no edge crosses the plane
    front = pts[in_front]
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
        self.corners = self.centre + (_CORNER_SIGNS * self.half) @ self.rotation.T
        self.radius = float(np.linalg.norm(self.half))


def scene_renderer(
    geometry: MapGeometry, image_size: tuple[int, int], rng: np.random.Generator
) -> Renderer:
    """The renderer of one scene: its ground texture, then its lighting, drawn from ``rng`` (the
    scene's :func:`~datamodules.synthetic.world.render_rng`)."""
    texture = ground_texture(geometry, rng)
    return Renderer(image_size, texture, random_lighting(rng))


def render_scene(scene: SceneLog, image_size: tuple[int, int], rng: np.random.Generator) -> None:
    """Fill ``frame.images`` for every frame of ``scene`` (six cameras, uint8 RGB)."""
    renderer = scene_renderer(scene.map, image_size, rng)
    for frame in scene.frames:
        frame.images = renderer.render(frame)
