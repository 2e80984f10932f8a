"""Write :class:`SceneLog` s as a nuScenes dataroot: the 13 JSON tables and the sample files.

Each scene's map comes from :mod:`~datamodules.synthetic.map_writer`, its CAN bus and synthetic
expansions from :mod:`~datamodules.synthetic.expansion_writer`; every record is named by
:func:`~datamodules.synthetic.tokens.token`.

The layout is the real one (``<dataroot>/<version>/*.json``, ``samples/CAM_*/*.jpg``,
``samples/LIDAR_TOP/*.pcd.bin``, ``maps/*.png``, ``maps/expansion/<location>.json``), so the
official devkit and any nuScenes reader load it unchanged. Tokens are md5 hashes of names, so the
same scenes give byte-identical files. Lidar sweeps are empty point clouds (0 points) that exist
only so paths resolve; ``num_lidar_pts`` is a range-based estimate for the annotated objects.
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from datamodules.rotations import yaw_quaternion
from datamodules.spec import CAMERA_NAMES, CATEGORY_TO_DETECTION, DEFAULT_IMAGE_SIZE, LIDAR_NAME
from datamodules.synthetic.expansion_writer import write_can_bus, write_synthetic_expansion
from datamodules.synthetic.map_writer import write_map_expansion, write_map_mask
from datamodules.synthetic.rig import SensorCalibration, camera_rig, lidar_calibration
from datamodules.synthetic.scene_types import SceneLog
from datamodules.synthetic.tokens import token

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
    write_map_mask(dataroot / map_file, sc)
    tables["map"].append(
        {
            "token": map_token,
            "log_tokens": [log_token],
            "category": "semantic_prior",
            "filename": map_file,
        }
    )
    write_map_expansion(dataroot / "maps" / "expansion" / f"{sc.location}.json", sc)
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
