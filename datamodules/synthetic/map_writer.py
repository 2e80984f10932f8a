"""The map of a written scene: the semantic-prior PNG and the devkit's map expansion JSON.

``maps/<token>.png`` holds the drivable area; ``maps/expansion/<location>.json`` the nodes,
lines and polygons with their layers (drivable area, road segments, crossings, dividers, stop
lines and traffic lights, lanes and their connectivity) as the nuScenes map expansion stores them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from datamodules.synthetic.scene_types import SceneLog
from datamodules.synthetic.tokens import token, traffic_light_tokens

MAP_MASK_RESOLUTION = 1.0  # metres per pixel of the semantic-prior PNG


def _map_bounds(sc: SceneLog) -> tuple[float, float]:
    shapes = [
        *sc.map.drivable_polygons,
        *sc.map.ped_crossings,
        *sc.map.lane_dividers,
        *sc.map.road_dividers,
    ]
    pts = (
        np.concatenate([np.asarray(s).reshape(-1, 2) for s in shapes])
        if shapes
        else np.zeros((1, 2))
    )
    ego = np.array([f.ego_translation[:2] for f in sc.frames])
    top = np.maximum(pts.max(axis=0), ego.max(axis=0)) + 50.0
    return float(top[0]), float(top[1])


def write_map_mask(path: Path, sc: SceneLog) -> None:
    """The semantic-prior PNG: drivable area in white, ``MAP_MASK_RESOLUTION`` m per pixel,
    row 0 at the map's top (largest y) as in nuScenes."""
    w, h = (int(v / MAP_MASK_RESOLUTION) + 1 for v in _map_bounds(sc))
    img = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(img)
    for poly in sc.map.drivable_polygons:
        pts = np.asarray(poly) / MAP_MASK_RESOLUTION
        draw.polygon([(float(x), float(h - 1 - y)) for x, y in pts], fill=255)
    img.save(path)


def write_map_expansion(path: Path, sc: SceneLog) -> None:
    """The map in the devkit's expansion format (nodes, lines, polygons and their layers)."""
    layers: dict[str, list] = {
        k: []
        for k in (
            "polygon",
            "node",
            "line",
            "drivable_area",
            "road_segment",
            "road_block",
            "lane",
            "ped_crossing",
            "walkway",
            "stop_line",
            "carpark_area",
            "road_divider",
            "lane_divider",
            "traffic_light",
            "lane_connector",
        )
    }
    counter = iter(range(10**9))

    def nodes(points: np.ndarray) -> list[str]:
        tokens = []
        for x, y in np.asarray(points, dtype=np.float64).reshape(-1, 2):
            t = token("node", sc.location, next(counter))
            layers["node"].append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
            tokens.append(t)
        return tokens

    def polygon(points: np.ndarray) -> str:
        t = token("polygon", sc.location, next(counter))
        layers["polygon"].append({"token": t, "exterior_node_tokens": nodes(points), "holes": []})
        return t

    def line(points: np.ndarray) -> tuple[str, list[str]]:
        t = token("line", sc.location, next(counter))
        node_tokens = nodes(points)
        layers["line"].append({"token": t, "node_tokens": node_tokens})
        return t, node_tokens

    drivable_token = token("drivable_area", sc.location)
    segment_tokens, segment_centres = [], []
    poly_tokens = []
    for k, poly in enumerate(sc.map.drivable_polygons):
        p_token = polygon(poly)
        poly_tokens.append(p_token)
        seg = token("road_segment", sc.location, k)
        layers["road_segment"].append(
            {
                "token": seg,
                "polygon_token": p_token,
                "is_intersection": False,
                "drivable_area_token": drivable_token,
            }
        )
        segment_tokens.append(seg)
        segment_centres.append(np.asarray(poly).mean(axis=0))
    if poly_tokens:
        layers["drivable_area"].append({"token": drivable_token, "polygon_tokens": poly_tokens})

    def segment_of(points: np.ndarray) -> str:
        if not segment_tokens:
            return ""
        c = np.asarray(points).mean(axis=0)
        return segment_tokens[int(np.argmin([np.linalg.norm(c - s) for s in segment_centres]))]

    for k, crossing in enumerate(sc.map.ped_crossings):
        layers["ped_crossing"].append(
            {
                "token": token("ped_crossing", sc.location, k),
                "polygon_token": polygon(crossing),
                "road_segment_token": segment_of(crossing),
            }
        )
    for k, divider in enumerate(sc.map.road_dividers):
        layers["road_divider"].append(
            {
                "token": token("road_divider", sc.location, k),
                "line_token": line(divider)[0],
                "road_segment_token": segment_of(divider),
            }
        )
    for k, divider in enumerate(sc.map.lane_dividers):
        line_token, node_tokens = line(divider)
        layers["lane_divider"].append(
            {
                "token": token("lane_divider", sc.location, k),
                "line_token": line_token,
                "lane_divider_segments": [
                    {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in node_tokens
                ],
            }
        )
    _write_stop_lines(sc, layers, polygon, line)
    arcline_paths, connectivity = _write_lanes(sc, layers, polygon, line)
    doc = {
        "version": "1.3",
        **layers,
        "arcline_path_3": arcline_paths,
        "connectivity": connectivity,
        "canvas_edge": list(_map_bounds(sc)),
    }
    path.write_text(json.dumps(doc))


def _write_stop_lines(
    sc: SceneLog,
    layers: dict[str, list],
    polygon: Callable[[np.ndarray], str],
    line: Callable[[np.ndarray], tuple[str, list[str]]],
) -> None:
    """``stop_line`` records (a thin polygon around each line) and, for signalised ones, their
    ``traffic_light`` records: a line from the head along the direction it faces, its pose and
    its three lamps, as real nuScenes maps store them."""
    for stop in sc.map.stop_lines:
        a, b = np.asarray(stop.points, dtype=np.float64)
        along = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
        normal = np.array([-along[1], along[0]]) * 0.25
        ring = np.stack([a - normal, b - normal, b + normal, a + normal])
        light_tokens = traffic_light_tokens(sc.location, stop)
        for light_token, (x, y, z, yaw) in zip(light_tokens, stop.light_poses, strict=True):
            head = np.array([x, y])
            facing = head + np.array([np.cos(yaw), np.sin(yaw)])
            layers["traffic_light"].append(
                {
                    "token": light_token,
                    "line_token": line(np.stack([head, facing]))[0],
                    "traffic_light_type": "VERTICAL",
                    "from_road_block_token": "",
                    "items": [
                        {
                            "color": colour,
                            "shape": "CIRCLE",
                            "rel_pos": {
                                "tx": 0.0,
                                "ty": 0.0,
                                "tz": dz,
                                "rx": 0.0,
                                "ry": 0.0,
                                "rz": 0.0,
                            },
                            "to_road_block_tokens": [],
                        }
                        for colour, dz in (("RED", 0.6), ("YELLOW", 0.0), ("GREEN", -0.6))
                    ],
                    "pose": {"tx": x, "ty": y, "tz": z, "rx": 0.0, "ry": 0.0, "rz": yaw},
                }
            )
        layers["stop_line"].append(
            {
                "token": token("stop_line", sc.location, stop.token),
                "polygon_token": polygon(ring),
                "stop_line_type": stop.kind,
                "ped_crossing_tokens": [],
                "traffic_light_tokens": light_tokens,
                "road_block_token": "",
            }
        )


def _write_lanes(
    sc: SceneLog,
    layers: dict[str, list],
    polygon: Callable[[np.ndarray], str],
    line: Callable[[np.ndarray], tuple[str, list[str]]],
) -> tuple[dict, dict]:
    """``lane`` and ``lane_connector`` records (polygon, start and end edge lines), their
    centrelines as ``arcline_path_3`` and the lane graph as ``connectivity``, keyed by token."""
    tokens = [token("lane", sc.location, k) for k in range(len(sc.map.lanes))]
    arcline_paths: dict[str, list] = {}
    connectivity: dict[str, dict[str, list[str]]] = {
        t: {"incoming": [], "outgoing": []} for t in tokens
    }
    for k, lane in enumerate(sc.map.lanes):
        t, ring = tokens[k], np.asarray(lane.polygon)
        half = len(ring) // 2  # right side forwards, then left side backwards
        if lane.connector:
            layers["lane_connector"].append({"token": t, "polygon_token": polygon(ring)})
        else:
            layers["lane"].append(
                {
                    "token": t,
                    "polygon_token": polygon(ring),
                    "lane_type": "CAR",
                    "from_edge_line_token": line(ring[[0, -1]])[0],
                    "to_edge_line_token": line(ring[[half - 1, half]])[0],
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                    "left_lane_divider_segment_nodes": [],
                    "right_lane_divider_segment_nodes": [],
                }
            )
        arcline_paths[t] = lane.arclines
        for j in lane.outgoing:
            connectivity[t]["outgoing"].append(tokens[j])
            connectivity[tokens[j]]["incoming"].append(t)
    return arcline_paths, connectivity
