"""The ground the cameras see: the scene's map rasterised into a colour texture.

Grass, sidewalks around the drivable area, asphalt with an edge line, dashed white lane
dividers, double yellow road dividers, stop lines and zebra crossings, with seeded noise and
stains; the renderer looks up where a ray meets the plane ``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw
from scipy.ndimage import minimum_filter

from datamodules.synthetic.scene_types import MapGeometry

TEXTURE_RESOLUTION = 0.15  # metres per texel
TEXTURE_MARGIN = 40.0


GRASS = np.array([88, 118, 62], dtype=np.float32)
SIDEWALK = np.array([168, 164, 156], dtype=np.float32)
ASPHALT = np.array([78, 78, 82], dtype=np.float32)
WHITE = np.array([236, 236, 230], dtype=np.float32)
YELLOW = np.array([226, 190, 60], dtype=np.float32)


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
        # one gather of whole texels; points off the raster see grass
        out = self.rgb.reshape(-1, 3)[np.where(inside, row * w + col, 0)]
        out[~inside] = GRASS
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
    # the road eroded by 0.3 m and by 0.5 m (the second erosion continues the first)
    eroded = minimum_filter(road_u8, size=2 * width(0.3) + 1)
    inner = eroded > 0
    inner2 = minimum_filter(eroded, size=2 * (width(0.5) - width(0.3)) + 1) > 0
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
    noise = rng.standard_normal(size=(h, w), dtype=np.float32)
    coarse = rng.normal(0.0, 5.0, size=(h // 40 + 2, w // 40 + 2)).astype(np.float32)
    patches = np.asarray(Image.fromarray(coarse).resize((w + 80, h + 80), Image.BILINEAR))
    patches = patches[40 : 40 + h, 40 : 40 + w]  # smooth stains, a few metres across
    # one colour channel at a time: broadcasting over a last axis of 3 is slow in numpy
    rgb = np.empty((h, w, 3), dtype=np.float32)
    grain, stain = 10.0 * noise, 2.0 * patches
    for c in range(3):
        np.add(GRASS[c] + grain, stain, out=rgb[..., c])
    texels, noise, patches = rgb.reshape(-1, 3), noise.reshape(-1, 1), patches.reshape(-1, 1)
    side_a = np.flatnonzero((np.asarray(side) > 0) & ~road_a)
    texels[side_a] = SIDEWALK + 4.0 * noise[side_a]
    road_i = np.flatnonzero(road_a)
    texels[road_i] = ASPHALT + 4.0 * noise[road_i] + patches[road_i]
    rgb[inner & ~inner2] = WHITE
    m = np.asarray(marks)
    rgb[(m == 1) & road_a] = WHITE
    rgb[(m == 2) & road_a] = YELLOW
    return GroundTexture(np.clip(rgb, 0, 255, out=rgb), float(x0), float(y0), resolution)
