"""The nuScenes map expansion as BEV targets: rasterised masks and fixed-size map vectors.

:func:`load_map_expansion` reads ``maps/expansion/<location>.json`` (the devkit's node / line /
polygon layers with drivable_area, lane_divider, road_divider and ped_crossing on top) into
numpy rings and polylines in the global frame. :func:`map_targets` moves the elements near a
sample into its lidar frame and builds the ``map_masks`` (cell centres inside polygons, cells a
divider passes through) and the ``map_vectors`` (polylines clipped to the grid range and resampled
to ``MAP_VECTOR_POINTS`` points, nearest first).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datamodules.nuscenes_reader import DatasetFormatError
from datamodules.spec import (
    MAP_CLASSES,
    MAP_VECTOR_CLASSES,
    MAP_VECTOR_POINTS,
    MAX_MAP_VECTORS,
    BEVGrid,
)

_LAYER_FIELDS = {
    "node": ("token", "x", "y"),
    "line": ("token", "node_tokens"),
    "polygon": ("token", "exterior_node_tokens", "holes"),
    "drivable_area": ("token", "polygon_tokens"),
    "ped_crossing": ("token", "polygon_token"),
    "lane_divider": ("token", "line_token"),
    "road_divider": ("token", "line_token"),
}

_warned_vector_overflow = False


@dataclass
class MapLayers:
    """Map elements of one location, global frame. A polygon is a list of rings (exterior first)."""

    drivable: list[list[np.ndarray]]
    dividers: list[np.ndarray]  # lane and road dividers, [K, 2] polylines
    crossings: list[list[np.ndarray]]


def load_map_expansion(path: Path) -> MapLayers:
    """Parse a devkit map expansion JSON, checking the layers and tokens the targets use."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetFormatError(
            f"map expansion {str(path)!r} cannot be read as JSON ({err})"
        ) from err
    if not isinstance(data, dict):
        raise DatasetFormatError(f"map expansion {str(path)!r}: expected a JSON object of layers")
    for layer, fields in _LAYER_FIELDS.items():
        rows = data.get(layer)
        if not isinstance(rows, list):
            raise DatasetFormatError(f"map expansion {str(path)!r}: missing layer list {layer!r}")
        for row in rows:
            missing = [f for f in fields if not isinstance(row, dict) or f not in row]
            if missing:
                raise DatasetFormatError(
                    f"map expansion {str(path)!r}: a {layer!r} record lacks field(s) {missing}"
                )

    nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in data["node"]}
    lines = {r["token"]: r["node_tokens"] for r in data["line"]}
    polygons = {r["token"]: r for r in data["polygon"]}

    def lookup(table: dict, token: str, layer: str):
        if token not in table:
            raise DatasetFormatError(
                f"map expansion {str(path)!r}: {layer} token {token!r} not found"
            )
        return table[token]

    def ring(node_tokens: list[str]) -> np.ndarray:
        return np.array([lookup(nodes, t, "node") for t in node_tokens], np.float64).reshape(-1, 2)

    def polygon(token: str) -> list[np.ndarray]:
        rec = lookup(polygons, token, "polygon")
        rings = [ring(rec["exterior_node_tokens"])]
        rings += [ring(h["node_tokens"]) for h in rec["holes"] if h.get("node_tokens")]
        return rings

    return MapLayers(
        drivable=[polygon(t) for r in data["drivable_area"] for t in r["polygon_tokens"]],
        dividers=[
            ring(lookup(lines, r["line_token"], "line"))
            for layer in ("lane_divider", "road_divider")
            for r in data[layer]
        ],
        crossings=[polygon(r["polygon_token"]) for r in data["ped_crossing"]],
    )


def _near(points: np.ndarray, center: np.ndarray, radius: float) -> bool:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return bool(np.all(lo <= center + radius) and np.all(hi >= center - radius))


def _cell_centres(grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    xs = grid.x_min + (np.arange(grid.width) + 0.5) * grid.resolution
    ys = grid.y_min + (np.arange(grid.height) + 0.5) * grid.resolution
    return xs, ys


def fill_polygon(rings: list[np.ndarray], grid: BEVGrid) -> np.ndarray:
    """bool [Hb, Wb]: cell centres inside the polygon (even-odd over all rings, so holes cut out)."""
    xs, ys = _cell_centres(grid)
    edges = [(r, np.roll(r, -1, axis=0)) for r in rings if len(r) >= 3]
    out = np.zeros(grid.shape, dtype=bool)
    if not edges:
        return out
    a = np.concatenate([e[0] for e in edges])
    b = np.concatenate([e[1] for e in edges])
    y = ys[:, None]
    crosses = (a[:, 1] <= y) != (b[:, 1] <= y)  # [Hb, E], half-open in y
    dy = np.where(a[:, 1] == b[:, 1], 1.0, b[:, 1] - a[:, 1])
    x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
    for row in np.flatnonzero(crosses.any(axis=1)):
        cuts = np.sort(x_at[row, crosses[row]])
        right_of = len(cuts) - np.searchsorted(cuts, xs, side="right")
        out[row] = right_of % 2 == 1
    return out


def draw_polyline(points: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """bool [Hb, Wb]: cells the polyline passes through (sampled every quarter cell).

    All segments are sampled in one array (``np.linspace``'s own values, per segment) rather
    than segment by segment: the per-segment loop was 90 % of preprocessing a scene.
    """
    out = np.zeros(grid.shape, dtype=bool)
    if len(points) < 2:
        return out
    a, delta = points[:-1], points[1:] - points[:-1]
    n = np.maximum(2, np.ceil(np.linalg.norm(delta, axis=1) / (grid.resolution / 4)) + 1)
    n = n.astype(np.int64)
    segment = np.repeat(np.arange(len(a)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)  # index within its segment
    t = k * np.repeat(1.0 / (n - 1), n)
    t[k == np.repeat(n - 1, n)] = 1.0  # as linspace, the endpoint exactly
    pts = a[segment] + t[:, None] * delta[segment]
    col = np.floor((pts[:, 0] - grid.x_min) / grid.resolution).astype(np.int64)
    row = np.floor((pts[:, 1] - grid.y_min) / grid.resolution).astype(np.int64)
    ok = (col >= 0) & (col < grid.width) & (row >= 0) & (row < grid.height)
    out[row[ok], col[ok]] = True
    return out


def clip_polyline(points: np.ndarray, grid: BEVGrid) -> list[np.ndarray]:
    """Pieces of a polyline inside the grid range (Liang-Barsky on each segment).

    A closed ring that leaves and re-enters the range yields its pieces with the one through the
    ring's first point joined across the seam. Clipping and joining run on all segments at once
    (a per-segment Python loop was most of the map preprocessing).
    """
    a, d = points[:-1], np.diff(points, axis=0)  # [S, 2]
    lo = np.array([grid.x_min, grid.y_min])
    hi = np.array([grid.x_max, grid.y_max])
    p = np.concatenate([-d, d], axis=1)  # [S, 4]: (-dx, -dy, dx, dy)
    q = np.concatenate([a - lo, hi - a], axis=1)
    ratio = np.divide(q, p, out=np.zeros_like(q), where=p != 0)
    t0 = np.max(np.where(p < 0, ratio, 0.0), axis=1, initial=0.0)
    t1 = np.min(np.where(p > 0, ratio, 1.0), axis=1, initial=1.0)
    # outside: parallel to an edge and beyond it, or entering after it has left
    outside = ((p == 0) & (q < 0)).any(axis=1) | (t0 > t1)
    starts, ends = a + t0[:, None] * d, a + t1[:, None] * d
    inside = ~outside
    # segment k runs on into k + 1 when both are inside and k does not leave the range
    runs_on = inside[:-1] & (t1[:-1] >= 1.0) & inside[1:]
    first = inside & ~np.concatenate([[False], runs_on])
    last = inside & ~np.concatenate([runs_on, [False]])
    pieces = [
        np.vstack([starts[i : i + 1], ends[i : j + 1]])
        for i, j in zip(np.flatnonzero(first), np.flatnonzero(last), strict=True)
    ]
    closed = len(points) > 2 and np.allclose(points[0], points[-1])
    seam = closed and len(pieces) > 1 and np.allclose(pieces[-1][-1], points[-1])
    if seam and np.allclose(pieces[0][0], points[0]):
        pieces[0] = np.vstack([pieces.pop()[:-1], pieces[0]])  # a ring's last piece runs on
    return pieces


def resample(points: np.ndarray, n: int = MAP_VECTOR_POINTS) -> np.ndarray:
    """``n`` points equally spaced by arc length along the polyline."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.linspace(0.0, dist[-1], n)
    return np.stack([np.interp(at, dist, points[:, 0]), np.interp(at, dist, points[:, 1])], 1)


def _distance_to_origin(points: np.ndarray) -> float:
    """Shortest distance from the lidar origin to a polyline (its segments, not just vertices)."""
    a, b = points[:-1], points[1:]
    d = b - a
    t = np.clip(-(a * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * d, axis=1).min())


def _closed(ring: np.ndarray) -> np.ndarray:
    return ring if np.allclose(ring[0], ring[-1]) else np.vstack([ring, ring[:1]])


def map_targets(
    layers: MapLayers, lidar2global: np.ndarray, grid: BEVGrid
) -> dict[str, np.ndarray]:
    """``map_masks`` (uint8 [3, Hb, Wb]), ``map_vectors`` and ``map_vector_labels`` of one sample."""
    global _warned_vector_overflow
    global2lidar = np.linalg.inv(lidar2global)
    center = lidar2global[:2, 3]
    corners = np.array([[grid.x_min, grid.y_min], [grid.x_max, grid.y_max]])
    radius = float(np.abs(corners).max() * np.sqrt(2.0))

    def local(points: np.ndarray) -> np.ndarray:
        return points @ global2lidar[:2, :2].T + global2lidar[:2, 3]

    drivable = [[local(r) for r in p] for p in layers.drivable if _near(p[0], center, radius)]
    crossings = [[local(r) for r in p] for p in layers.crossings if _near(p[0], center, radius)]
    dividers = [local(d) for d in layers.dividers if len(d) >= 2 and _near(d, center, radius)]

    masks = np.zeros((len(MAP_CLASSES), *grid.shape), dtype=bool)
    for poly in drivable:
        masks[MAP_CLASSES.index("drivable_area")] |= fill_polygon(poly, grid)
    for line in dividers:
        masks[MAP_CLASSES.index("lane_divider")] |= draw_polyline(line, grid)
    for poly in crossings:
        masks[MAP_CLASSES.index("ped_crossing")] |= fill_polygon(poly, grid)

    vectors: list[tuple[float, np.ndarray, int]] = []
    sources = (
        [(d, "divider") for d in dividers]
        + [(_closed(p[0]), "ped_crossing") for p in crossings]
        + [(_closed(r), "boundary") for p in drivable for r in p]
    )
    for line, name in sources:
        for piece in clip_polyline(line, grid):
            if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() < 1e-6:
                continue
            nearest = _distance_to_origin(piece)
            vectors.append((nearest, resample(piece), MAP_VECTOR_CLASSES.index(name)))
    vectors.sort(key=lambda v: v[0])
    if len(vectors) > MAX_MAP_VECTORS and not _warned_vector_overflow:
        warnings.warn(
            f"a sample has {len(vectors)} map vectors in the BEV grid; keeping the nearest "
            f"MAX_MAP_VECTORS={MAX_MAP_VECTORS} (warned once)",
            stacklevel=2,
        )
        _warned_vector_overflow = True
    vectors = vectors[:MAX_MAP_VECTORS]
    out_vec = np.zeros((MAX_MAP_VECTORS, MAP_VECTOR_POINTS, 2), np.float32)
    out_lab = np.full(MAX_MAP_VECTORS, -1, np.int64)
    for k, (_, pts, label) in enumerate(vectors):
        out_vec[k] = pts
        out_lab[k] = label
    return {
        "map_masks": masks.astype(np.uint8),
        "map_vectors": out_vec,
        "map_vector_labels": out_lab,
    }
