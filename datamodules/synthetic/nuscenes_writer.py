"""Write :class:`SceneLog` s as a nuScenes dataroot: the 13 JSON tables, images, map expansion.

The layout is the real one (``<dataroot>/<version>/*.json``, ``samples/CAM_*/*.jpg``,
``samples/LIDAR_TOP/*.pcd.bin``, ``maps/*.png``, ``maps/expansion/<location>.json``), so the
official devkit and any nuScenes reader load it unchanged. Tokens are md5 hashes of names, so the
same scenes give byte-identical files. Lidar sweeps are empty point clouds (0 points) that exist
only so paths resolve; ``num_lidar_pts`` is a range-based estimate for the annotated objects.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from datamodules.nuscenes_reader import (
    SYNTHETIC_EXPANSION_VERSION,
    can_bus_file,
    synthetic_file,
)
from datamodules.rotations import yaw_quaternion
from datamodules.spec import CAMERA_NAMES, CATEGORY_TO_DETECTION, DEFAULT_IMAGE_SIZE, LIDAR_NAME
from datamodules.synthetic.rig import SensorCalibration, camera_rig, lidar_calibration
from datamodules.synthetic.scene_types import SampleScenario, SceneLog, StopLineGeometry

JPEG_QUALITY = 90
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY_LEVELS = {"1": "v0-40", "2": "v40-60", "3": "v60-80", "4": "v80-100"}
MAP_MASK_RESOLUTION = 1.0  # metres per pixel of the semantic-prior PNG


def token(*parts: object) -> str:
    """Deterministic 32-hex token from a record's identifying names."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _image_size(scenes: Sequence[SceneLog], fallback: tuple[int, int] | None) -> tuple[int, int]:
    sizes = {
        (img.shape[1], img.shape[0])
        for sc in scenes
        for f in sc.frames
        if f.images is not None
        for img in f.images.values()
    }
    if len(sizes) > 1:
        raise ValueError(f"all camera images must share one size, got {sorted(sizes)}")
    if sizes:
        size = sizes.pop()
        if fallback is not None and tuple(fallback) != size:
            raise ValueError(f"image_size={fallback} does not match the frames' images {size}")
        return size
    return tuple(fallback) if fallback is not None else DEFAULT_IMAGE_SIZE  # type: ignore[return-value]


def _check(scenes: Sequence[SceneLog]) -> None:
    names = [sc.name for sc in scenes]
    if len(set(names)) != len(names):
        raise ValueError("scene names must be unique")
    for sc in scenes:
        if not sc.frames:
            raise ValueError(f"scene {sc.name!r} has no frames")
        stamps = [f.timestamp_us for f in sc.frames]
        if any(b <= a for a, b in zip(stamps, stamps[1:], strict=False)):
            raise ValueError(f"scene {sc.name!r}: frame timestamps must increase")
        for f in sc.frames:
            if f.images is not None and set(f.images) != set(CAMERA_NAMES):
                raise ValueError(f"scene {sc.name!r}: Frame.images needs exactly {CAMERA_NAMES}")
            for a in f.agents:
                if a.attribute and a.attribute not in ATTRIBUTES:
                    raise ValueError(f"agent {a.instance_id!r}: unknown attribute {a.attribute!r}")
                if a.visibility not in VISIBILITY_LEVELS:
                    raise ValueError(f"agent {a.instance_id!r}: visibility must be one of 1-4")


def _jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def _lidar_points(size: tuple[float, float, float], distance: float) -> int:
    """A plausible lidar hit count: falls with range squared, grows with the object's side."""
    w, length, h = size
    return max(1, round(3000.0 * (max(w, length) * h) / max(distance, 2.0) ** 2))


def _calibration_record(scene: str, cal: SensorCalibration) -> dict:
    return {
        "token": token("calibrated_sensor", scene, cal.channel),
        "sensor_token": token("sensor", cal.channel),
        "translation": list(cal.translation),
        "rotation": list(cal.rotation),
        "camera_intrinsic": [] if cal.intrinsic is None else cal.intrinsic.tolist(),
    }


def write_dataroot(
    dataroot: Path,
    version: str,
    scenes: Sequence[SceneLog],
    image_size: tuple[int, int] | None = None,
) -> None:
    """Write ``scenes`` under ``dataroot`` as nuScenes ``version``.

    Frames without images get uniform grey pictures of ``image_size`` (default
    ``DEFAULT_IMAGE_SIZE``); with images, their size is used and must match ``image_size``.
    """
    dataroot = Path(dataroot)
    if not scenes:
        raise ValueError("write_dataroot needs at least one scene")
    _check(scenes)
    size = _image_size(scenes, image_size)
    sensors = [*camera_rig(size), lidar_calibration()]
    grey = _jpeg(np.full((size[1], size[0], 3), 128, dtype=np.uint8))
    tables: dict[str, list[dict]] = {
        name: []
        for name in (
            "attribute",
            "calibrated_sensor",
            "category",
            "ego_pose",
            "instance",
            "log",
            "map",
            "sample",
            "sample_annotation",
            "sample_data",
            "scene",
            "sensor",
            "visibility",
        )
    }
    tables["attribute"] = [
        {"token": token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES
    ]
    tables["visibility"] = [
        {"token": k, "level": v, "description": f"visibility of whole object is between {v[1:]}%"}
        for k, v in VISIBILITY_LEVELS.items()
    ]
    tables["sensor"] = [
        {
            "token": token("sensor", c),
            "channel": c,
            "modality": "camera" if c != LIDAR_NAME else "lidar",
        }
        for c in (*CAMERA_NAMES, LIDAR_NAME)
    ]
    categories = sorted(
        set(CATEGORY_TO_DETECTION)
        | {a.category for sc in scenes for f in sc.frames for a in f.agents}
    )
    tables["category"] = [
        {"token": token("category", c), "name": c, "description": c} for c in categories
    ]
    for d in ("samples", "maps/expansion"):
        (dataroot / d).mkdir(parents=True, exist_ok=True)
    for channel in (*CAMERA_NAMES, LIDAR_NAME):
        (dataroot / "samples" / channel).mkdir(exist_ok=True)

    for sc in scenes:
        _write_scene(dataroot, sc, sensors, grey, tables)
        if sc.can_bus:
            write_can_bus(dataroot, sc)
        if any(frame.scenario is not None for frame in sc.frames):
            write_synthetic_expansion(dataroot, sc)

    table_dir = dataroot / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows, indent=0))


def _write_scene(
    dataroot: Path, sc: SceneLog, sensors, grey: bytes, tables: dict[str, list[dict]]
) -> None:
    log_token, map_token = token("log", sc.name), token("map", sc.location, sc.name)
    scene_token = token("scene", sc.name)
    sample_tokens = [token("sample", sc.name, i) for i in range(len(sc.frames))]
    tables["log"].append(
        {
            "token": log_token,
            "logfile": sc.name,
            "vehicle": "synth",
            "date_captured": "2018-08-01",
            "location": sc.location,
        }
    )
    map_file = f"maps/{map_token}.png"
    _write_map_mask(dataroot / map_file, sc)
    tables["map"].append(
        {
            "token": map_token,
            "log_tokens": [log_token],
            "category": "semantic_prior",
            "filename": map_file,
        }
    )
    _write_expansion(dataroot / "maps" / "expansion" / f"{sc.location}.json", sc)
    tables["scene"].append(
        {
            "token": scene_token,
            "log_token": log_token,
            "nbr_samples": len(sc.frames),
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": sc.name,
            "description": sc.description,
        }
    )
    tables["calibrated_sensor"].extend(_calibration_record(sc.name, cal) for cal in sensors)

    def link(seq: list[str], i: int) -> tuple[str, str]:
        return (seq[i - 1] if i > 0 else "", seq[i + 1] if i + 1 < len(seq) else "")

    sd_tokens = {
        cal.channel: [token("sample_data", sc.name, cal.channel, i) for i in range(len(sc.frames))]
        for cal in sensors
    }
    # one contiguous annotation chain per instance, in frame order
    chains: dict[str, list[tuple[int, object]]] = {}
    for i, frame in enumerate(sc.frames):
        for agent in frame.agents:
            chains.setdefault(agent.instance_id, []).append((i, agent))
    for i, frame in enumerate(sc.frames):
        prev, nxt = link(sample_tokens, i)
        tables["sample"].append(
            {
                "token": sample_tokens[i],
                "timestamp": frame.timestamp_us,
                "prev": prev,
                "next": nxt,
                "scene_token": scene_token,
            }
        )
        pose = {
            "translation": [float(v) for v in frame.ego_translation],
            "rotation": list(yaw_quaternion(frame.ego_yaw)),
            "timestamp": frame.timestamp_us,
        }
        for cal in sensors:
            sd = sd_tokens[cal.channel][i]
            is_cam = cal.channel != LIDAR_NAME
            ext = "jpg" if is_cam else "pcd.bin"
            filename = f"samples/{cal.channel}/{sc.name}__{cal.channel}__{frame.timestamp_us}.{ext}"
            if is_cam:
                data = grey if frame.images is None else _jpeg(frame.images[cal.channel])
            else:
                data = b""  # an empty point cloud: 0 points of 5 float32
            (dataroot / filename).write_bytes(data)
            prev_sd, next_sd = link(sd_tokens[cal.channel], i)
            tables["ego_pose"].append({"token": token("ego_pose", sd), **pose})
            tables["sample_data"].append(
                {
                    "token": sd,
                    "sample_token": sample_tokens[i],
                    "ego_pose_token": token("ego_pose", sd),
                    "calibrated_sensor_token": token("calibrated_sensor", sc.name, cal.channel),
                    "timestamp": frame.timestamp_us,
                    "fileformat": "jpg" if is_cam else "pcd",
                    "is_key_frame": True,
                    "height": cal.height,
                    "width": cal.width,
                    "filename": filename,
                    "prev": prev_sd,
                    "next": next_sd,
                }
            )
    for instance_id, chain in chains.items():
        ann_tokens = [token("sample_annotation", sc.name, instance_id, i) for i, _ in chain]
        inst_token = token("instance", sc.name, instance_id)
        category = chain[0][1].category
        for k, (i, agent) in enumerate(chain):
            if agent.category != category:
                raise ValueError(f"instance {instance_id!r} changes category in scene {sc.name!r}")
            prev, nxt = link(ann_tokens, k)
            frame = sc.frames[i]
            dist = float(
                np.hypot(
                    agent.center[0] - frame.ego_translation[0],
                    agent.center[1] - frame.ego_translation[1],
                )
            )
            tables["sample_annotation"].append(
                {
                    "token": ann_tokens[k],
                    "sample_token": sample_tokens[i],
                    "instance_token": inst_token,
                    "visibility_token": agent.visibility,
                    "attribute_tokens": [token("attribute", agent.attribute)]
                    if agent.attribute
                    else [],
                    "translation": [float(v) for v in agent.center],
                    "size": [float(v) for v in agent.size],
                    "rotation": list(yaw_quaternion(agent.yaw)),
                    "prev": prev,
                    "next": nxt,
                    "num_lidar_pts": _lidar_points(agent.size, dist),
                    "num_radar_pts": max(0, _lidar_points(agent.size, dist) // 40),
                }
            )
        tables["instance"].append(
            {
                "token": inst_token,
                "category_token": token("category", category),
                "nbr_annotations": len(chain),
                "first_annotation_token": ann_tokens[0],
                "last_annotation_token": ann_tokens[-1],
            }
        )


def write_can_bus(dataroot: Path, sc: SceneLog) -> None:
    """``can_bus/<scene>_pose.json`` in the expansion's layout (quaternions w, x, y, z)."""
    path = can_bus_file(dataroot, sc.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    messages = [
        {
            "utime": m.utime,
            "pos": list(m.translation),
            "orientation": list(yaw_quaternion(m.yaw)),
            "vel": list(m.velocity),
            "accel": list(m.acceleration),
            "rotation_rate": list(m.rotation_rate),
        }
        for m in sc.can_bus
    ]
    path.write_text(json.dumps(messages, indent=0))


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


def _write_map_mask(path: Path, sc: SceneLog) -> None:
    """The semantic-prior PNG: drivable area in white, ``MAP_MASK_RESOLUTION`` m per pixel,
    row 0 at the map's top (largest y) as in nuScenes."""
    w, h = (int(v / MAP_MASK_RESOLUTION) + 1 for v in _map_bounds(sc))
    img = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(img)
    for poly in sc.map.drivable_polygons:
        pts = np.asarray(poly) / MAP_MASK_RESOLUTION
        draw.polygon([(float(x), float(h - 1 - y)) for x, y in pts], fill=255)
    img.save(path)


def _write_expansion(path: Path, sc: SceneLog) -> None:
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


def traffic_light_tokens(location: str, stop_line: StopLineGeometry) -> list[str]:
    """The ``traffic_light`` tokens of a signalised stop line's heads, in its order."""
    return [
        token("traffic_light", location, stop_line.token, k)
        for k in range(len(stop_line.light_poses))
    ]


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


def write_synthetic_expansion(dataroot: Path, sc: SceneLog) -> None:
    """``synthetic/<scene>.json``: the scene's scenarios and, per sample, what decides its next
    3 s (ability, cause tags), the lights' states by ``traffic_light`` token, the next stop line
    on the ego's route with what it demands, and the instances whose brake lamps are lit."""
    lights = {stop.token: traffic_light_tokens(sc.location, stop) for stop in sc.map.stop_lines}
    samples = []
    for i, frame in enumerate(sc.frames):
        info = frame.scenario or SampleScenario()
        states = {
            t: colour.upper()
            for approach, colour in info.light_states.items()
            for t in lights[approach]
        }
        samples.append(
            {
                "sample_token": token("sample", sc.name, i),
                "ability": info.ability,
                "tags": list(info.tags),
                "light_states": states,
                "stop_line": None
                if info.stop_line is None
                else np.round(info.stop_line, 3).tolist(),
                "stop_rule": info.stop_rule,
                "brake_lights": [
                    token("instance", sc.name, a.instance_id)
                    for a in frame.agents
                    if a.brake_lights
                ],
            }
        )
    doc = {
        "version": SYNTHETIC_EXPANSION_VERSION,
        "scene_token": token("scene", sc.name),
        "scene_name": sc.name,
        "scenarios": list(sc.scenarios),
        "samples": samples,
    }
    path = synthetic_file(dataroot, sc.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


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
