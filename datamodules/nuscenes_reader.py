"""Load, validate and index the 13 nuScenes tables of a dataroot (synthetic or real).

The reader checks what the target code relies on before any number is computed: every table file
exists and is a JSON list of records, every record has the fields used downstream, every token a
record points to exists, and every file name stays inside the dataroot. Anything wrong raises
:class:`DatasetFormatError` naming the file, the field and what was expected, so a broken dataroot
never surfaces as a traceback deep in numpy or PIL. The per-scene CAN bus and synthetic
expansion files beside the tables are read by :mod:`datamodules.scene_files`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from PIL import Image

from datamodules.errors import DatasetFormatError
from datamodules.rotations import quaternion_to_matrix
from datamodules.scene_files import (  # noqa: F401 (the writer imports the version from here)
    SYNTHETIC_EXPANSION_VERSION,
    can_bus_file,
    load_can_bus,
    load_scenario_labels,
    synthetic_file,
)
from datamodules.spec import (
    CAMERA_NAMES,
    CATEGORY_TO_DETECTION,
    DETECTION_CLASSES,
    LIDAR_NAME,
)
from datamodules.targets import FrameBoxes, ScenarioLabels, SceneInputs, box_velocity, yaw_of

# table -> fields the reader uses (the devkit's schema has more; extra fields are ignored).
REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "attribute": ("token", "name"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "category": ("token", "name"),
    "ego_pose": ("token", "timestamp", "rotation", "translation"),
    "instance": ("token", "category_token", "first_annotation_token"),
    "log": ("token", "location"),
    "map": ("token", "log_tokens", "filename"),
    "sample": ("token", "timestamp", "prev", "next", "scene_token"),
    "sample_annotation": (
        "token",
        "sample_token",
        "instance_token",
        "attribute_tokens",
        "translation",
        "size",
        "rotation",
        "prev",
        "next",
    ),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "is_key_frame",
        "filename",
        "width",
        "height",
    ),
    "scene": ("token", "log_token", "nbr_samples", "first_sample_token", "name"),
    "sensor": ("token", "channel", "modality"),
    "visibility": ("token", "level"),
}
TABLES: tuple[str, ...] = tuple(REQUIRED_FIELDS)

# (table, field, referenced table, may be empty)
_REFERENCES: tuple[tuple[str, str, str, bool], ...] = (
    ("calibrated_sensor", "sensor_token", "sensor", False),
    ("instance", "category_token", "category", False),
    ("instance", "first_annotation_token", "sample_annotation", False),
    ("sample", "scene_token", "scene", False),
    ("sample", "prev", "sample", True),
    ("sample", "next", "sample", True),
    ("sample_annotation", "sample_token", "sample", False),
    ("sample_annotation", "instance_token", "instance", False),
    ("sample_annotation", "prev", "sample_annotation", True),
    ("sample_annotation", "next", "sample_annotation", True),
    ("sample_data", "sample_token", "sample", False),
    ("sample_data", "ego_pose_token", "ego_pose", False),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", False),
    ("scene", "log_token", "log", False),
    ("scene", "first_sample_token", "sample", False),
)


def safe_path(dataroot: Path, filename: str, source: str) -> Path:
    """``dataroot / filename``, refusing absolute names and names that climb out with ``..``."""
    name = PurePosixPath(filename.replace("\\", "/"))
    if not filename or name.is_absolute() or ".." in name.parts or Path(filename).is_absolute():
        raise DatasetFormatError(
            f"{source}: file name {filename!r} must be a relative path inside the dataroot"
        )
    path = (dataroot / name).resolve()
    if not path.is_relative_to(dataroot.resolve()):
        raise DatasetFormatError(f"{source}: file name {filename!r} leads outside the dataroot")
    return path


def pose_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """4 x 4 rigid transform from a nuScenes translation and (w, x, y, z) quaternion."""
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(np.asarray(rotation, dtype=np.float64))
    out[:3, 3] = np.asarray(translation, dtype=np.float64)
    return out


@dataclass(frozen=True)
class CameraInput:
    """One camera at one keyframe: where its image is and how it maps to the global frame."""

    image_path: Path
    cam2global: np.ndarray  # 4 x 4
    intrinsic: np.ndarray  # 3 x 3, at the stored image size
    size: tuple[int, int]  # stored (width, height)


def read_table(table_dir: Path, name: str) -> list[Any]:
    """The records of one table file; DatasetFormatError if it is missing, not JSON or not a
    list (the records themselves are checked by :class:`NuScenesTables`)."""
    path = Path(table_dir) / f"{name}.json"
    if not path.is_file():
        raise DatasetFormatError(f"missing nuScenes table {str(path)!r}")
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetFormatError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(rows, list):
        raise DatasetFormatError(f"{path}: expected a JSON list of records")
    return rows


class NuScenesTables:
    """The validated tables of one dataroot and version, with token indices and scene order."""

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise DatasetFormatError(f"dataroot {str(self.dataroot)!r} does not exist")
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            raise DatasetFormatError(
                f"dataroot {str(self.dataroot)!r} has no version folder {version!r} "
                f"(expected {str(self.table_dir)!r} holding the nuScenes JSON tables)"
            )
        self.tables = {name: self._load_table(name) for name in TABLES}
        self.index = {name: {r["token"]: r for r in rows} for name, rows in self.tables.items()}
        self._check_references()
        self.channel_of = {
            cs["token"]: self.get("sensor", cs["sensor_token"], "calibrated_sensor.json")["channel"]
            for cs in self.tables["calibrated_sensor"]
        }
        self._keyframe_data: dict[tuple[str, str], dict] = {}
        for sd in self.tables["sample_data"]:
            if sd["is_key_frame"]:
                channel = self.channel_of[sd["calibrated_sensor_token"]]
                self._keyframe_data[(sd["sample_token"], channel)] = sd
        self._annotations_of: dict[str, list[dict]] = {}
        for ann in self.tables["sample_annotation"]:
            self._annotations_of.setdefault(ann["sample_token"], []).append(ann)
        self.scenes = sorted(self.tables["scene"], key=lambda s: s["name"])
        self.scene_samples = [self._chain(scene) for scene in self.scenes]
        self.instance_index = {r["token"]: k for k, r in enumerate(self.tables["instance"])}

    def table_files(self) -> list[Path]:
        return [self.table_dir / f"{name}.json" for name in TABLES]

    def _load_table(self, name: str) -> list[dict]:
        path = self.table_dir / f"{name}.json"
        rows = read_table(self.table_dir, name)
        for k, row in enumerate(rows):
            if not isinstance(row, dict):
                raise DatasetFormatError(f"{path}: record {k} is not a JSON object")
            missing = [f for f in REQUIRED_FIELDS[name] if f not in row]
            if missing:
                raise DatasetFormatError(
                    f"{path}: record {k} (token {row.get('token')!r}) lacks field(s) {missing}"
                )
        return rows

    def _check_references(self) -> None:
        for table, fld, target, may_be_empty in _REFERENCES:
            known = self.index[target]
            for row in self.tables[table]:
                tok = row[fld]
                if tok == "" and may_be_empty:
                    continue
                if tok not in known:
                    raise DatasetFormatError(
                        f"{self.table_dir / (table + '.json')}: record {row['token']!r} field "
                        f"{fld!r} points to {target} token {tok!r}, which {target}.json lacks"
                    )
        for row in self.tables["map"]:
            for tok in row["log_tokens"]:
                if tok not in self.index["log"]:
                    raise DatasetFormatError(
                        f"{self.table_dir / 'map.json'}: record {row['token']!r} field "
                        f"'log_tokens' points to log token {tok!r}, which log.json lacks"
                    )

    def get(self, table: str, token: str, source: str) -> dict:
        try:
            return self.index[table][token]
        except KeyError:
            raise DatasetFormatError(
                f"{source}: {table} token {token!r} not found in {table}.json"
            ) from None

    def _chain(self, scene: dict) -> list[str]:
        """Sample tokens of a scene in time order, following ``next`` from the first sample."""
        tokens, tok = [], scene["first_sample_token"]
        while tok:
            sample = self.index["sample"][tok]
            if sample["scene_token"] != scene["token"] or len(tokens) > 100_000:
                raise DatasetFormatError(
                    f"{self.table_dir / 'sample.json'}: the next-chain of scene {scene['name']!r} "
                    f"leaves the scene at sample {tok!r}"
                )
            tokens.append(tok)
            tok = sample["next"]
        return tokens

    def location(self, scene_index: int) -> str:
        return self.get("log", self.scenes[scene_index]["log_token"], "scene.json")["location"]

    def keyframe_data(self, sample_token: str, channel: str) -> dict:
        try:
            return self._keyframe_data[(sample_token, channel)]
        except KeyError:
            raise DatasetFormatError(
                f"{self.table_dir / 'sample_data.json'}: sample {sample_token!r} has no key-frame "
                f"sample_data for channel {channel!r}"
            ) from None

    def annotations(self, sample_token: str) -> list[dict]:
        return self._annotations_of.get(sample_token, [])

    def sensor2global(self, sd: dict) -> np.ndarray:
        """sensor -> ego (calibrated_sensor) then ego -> global (the sample_data's ego pose)."""
        cs = self.index["calibrated_sensor"][sd["calibrated_sensor_token"]]
        ego = self.index["ego_pose"][sd["ego_pose_token"]]
        return pose_matrix(ego["translation"], ego["rotation"]) @ pose_matrix(
            cs["translation"], cs["rotation"]
        )

    def lidar2global(self, sample_token: str) -> np.ndarray:
        return self.sensor2global(self.keyframe_data(sample_token, LIDAR_NAME))

    def cameras(self, sample_token: str) -> list[CameraInput]:
        """The six key-frame cameras of a sample in ``CAMERA_NAMES`` order."""
        out = []
        for name in CAMERA_NAMES:
            sd = self.keyframe_data(sample_token, name)
            cs = self.index["calibrated_sensor"][sd["calibrated_sensor_token"]]
            source = f"{self.table_dir / 'calibrated_sensor.json'} record {cs['token']!r}"
            intrinsic = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
            if intrinsic.shape != (3, 3):
                raise DatasetFormatError(f"{source}: camera_intrinsic must be 3 x 3 for {name}")
            path = safe_path(self.dataroot, sd["filename"], f"sample_data.json {sd['token']!r}")
            size = (int(sd["width"]), int(sd["height"]))
            out.append(CameraInput(path, self.sensor2global(sd), intrinsic, size))
        return out

    def scene_inputs(self, scene_index: int) -> SceneInputs:
        """Poses and detection-class boxes of one scene's samples (global frame)."""
        tokens = self.scene_samples[scene_index]
        lidar = [self.keyframe_data(tok, LIDAR_NAME) for tok in tokens]
        ego2global = [
            pose_matrix(e["translation"], e["rotation"])
            for e in (self.index["ego_pose"][sd["ego_pose_token"]] for sd in lidar)
        ]
        return SceneInputs(
            timestamps=np.array([self.index["sample"][t]["timestamp"] for t in tokens], np.int64),
            ego2global=np.stack(ego2global),
            lidar2global=np.stack([self.sensor2global(sd) for sd in lidar]),
            boxes=[self._frame_boxes(tok) for tok in tokens],
            can_bus=self.can_bus(scene_index),
            scenario=self.scenario_labels(scene_index),
        )

    def scenario_labels(self, scene_index: int) -> ScenarioLabels | None:
        """The scene's synthetic expansion labels, None without the file (real nuScenes)."""
        path = synthetic_file(self.dataroot, self.scenes[scene_index]["name"])
        if not path.is_file():
            return None
        return load_scenario_labels(path, self.scene_samples[scene_index])

    def can_bus(self, scene_index: int) -> np.ndarray | None:
        """The scene's CAN bus messages (:func:`load_can_bus`), None without the expansion file
        (real nuScenes lacks it for a few scenes; ego status then comes from the poses)."""
        path = can_bus_file(self.dataroot, self.scenes[scene_index]["name"])
        return load_can_bus(path) if path.is_file() else None

    def _frame_boxes(self, sample_token: str) -> FrameBoxes:
        rows = []
        source = str(self.table_dir / "sample_annotation.json")
        for ann in self.annotations(sample_token):
            category = self.index["category"][
                self.index["instance"][ann["instance_token"]]["category_token"]
            ]["name"]
            if category not in CATEGORY_TO_DETECTION:
                continue
            center = np.asarray(ann["translation"], dtype=np.float64)
            size = np.asarray(ann["size"], dtype=np.float64)
            if center.shape != (3,) or size.shape != (3,) or np.shape(ann["rotation"]) != (4,):
                raise DatasetFormatError(
                    f"{source}: record {ann['token']!r} needs translation [3], size [3] and "
                    f"rotation [4] (w, x, y, z)"
                )
            velocity = box_velocity(
                self._position_time(ann["prev"]),
                self._position_time(ann["token"]),
                self._position_time(ann["next"]),
            )[:2]
            rows.append(
                (
                    center,
                    size,
                    yaw_of(quaternion_to_matrix(np.asarray(ann["rotation"], np.float64))),
                    np.nan_to_num(velocity, nan=0.0),
                    DETECTION_CLASSES.index(CATEGORY_TO_DETECTION[category]),
                    self.instance_index[ann["instance_token"]],
                )
            )
        if not rows:
            return FrameBoxes(
                np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)),
                np.zeros(0, np.int64), np.zeros(0, np.int64),
            )  # fmt: skip
        center, size, yaw, vel, label, inst = zip(*rows, strict=True)
        return FrameBoxes(
            np.stack(center),
            np.stack(size),
            np.array(yaw),
            np.stack(vel),
            np.array(label, np.int64),
            np.array(inst, np.int64),
        )

    def _position_time(self, ann_token: str) -> tuple[np.ndarray, float] | None:
        if not ann_token:
            return None
        ann = self.index["sample_annotation"][ann_token]
        return np.asarray(ann["translation"], np.float64), 1e-6 * float(
            self.index["sample"][ann["sample_token"]]["timestamp"]
        )

    def map_file(self, location: str) -> Path:
        """The devkit's map expansion JSON for a log location."""
        path = self.dataroot / "maps" / "expansion" / f"{location}.json"
        if not path.is_file():
            raise DatasetFormatError(
                f"missing map expansion {str(path)!r} for log location {location!r}"
            )
        return path


def load_image(path: Path, size: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """Decode one camera image, check its stored size, resize to ``image_size``; uint8 [H, W, 3]."""
    if not path.is_file():
        raise DatasetFormatError(f"missing camera image {str(path)!r}")
    try:
        with Image.open(path) as img:
            img.load()
            rgb = img.convert("RGB")
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        raise DatasetFormatError(f"camera image {str(path)!r} cannot be decoded ({err})") from err
    if rgb.size != size:
        raise DatasetFormatError(
            f"camera image {str(path)!r} is {rgb.size[0]} x {rgb.size[1]} but sample_data.json "
            f"says {size[0]} x {size[1]}"
        )
    if rgb.size != tuple(image_size):
        rgb = rgb.resize(tuple(image_size), Image.BILINEAR)
    return np.asarray(rgb, dtype=np.uint8)
