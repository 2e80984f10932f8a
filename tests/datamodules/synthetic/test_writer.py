"""The nuScenes writer: deterministic files, consistent tables, and the devkit can walk them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datamodules.spec import CAMERA_NAMES, LIDAR_NAME
from datamodules.synthetic.generate import generate_dataroot
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.scene_types import AgentState, Frame, MapGeometry, SceneLog

TABLES = (
    "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
    "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility",
)  # fmt: skip


def _tables(root: Path, version: str = "v1.0-mini") -> dict[str, list[dict]]:
    return {n: json.loads((root / version / f"{n}.json").read_text()) for n in TABLES}


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_identical_files_and_another_seed_does_not(
    small_dataroot: Path, tmp_path: Path
) -> None:
    again = generate_dataroot(
        tmp_path / "a", 2, 7, (64, 36), "v1.0-mini", workers=2, samples_per_scene=4
    )
    other = generate_dataroot(
        tmp_path / "b", 2, 8, (64, 36), "v1.0-mini", workers=1, samples_per_scene=4
    )
    first = _files(small_dataroot)
    assert _files(again) == first  # also independent of the number of workers
    second = _files(other)
    assert second["v1.0-mini/sample_annotation.json"] != first["v1.0-mini/sample_annotation.json"]
    jpgs = sorted(k for k in first if k.endswith(".jpg"))
    assert len(jpgs) == 2 * 4 * 6


def test_every_token_reference_resolves_and_chains_are_complete(small_dataroot: Path) -> None:
    t = _tables(small_dataroot)
    ids = {name: {r["token"]: r for r in rows} for name, rows in t.items()}
    for name, rows in t.items():
        assert len(ids[name]) == len(rows), f"duplicate tokens in {name}"
    refs = {
        "sample": {"scene_token": "scene"},
        "sample_data": {
            "sample_token": "sample",
            "ego_pose_token": "ego_pose",
            "calibrated_sensor_token": "calibrated_sensor",
        },
        "sample_annotation": {
            "sample_token": "sample",
            "instance_token": "instance",
            "visibility_token": "visibility",
        },
        "calibrated_sensor": {"sensor_token": "sensor"},
        "instance": {
            "category_token": "category",
            "first_annotation_token": "sample_annotation",
            "last_annotation_token": "sample_annotation",
        },
        "scene": {
            "log_token": "log",
            "first_sample_token": "sample",
            "last_sample_token": "sample",
        },
    }
    for table, fields in refs.items():
        for row in t[table]:
            for field, target in fields.items():
                assert row[field] in ids[target], f"{table}.{field} does not resolve"
    for ann in t["sample_annotation"]:
        assert all(a in ids["attribute"] for a in ann["attribute_tokens"])
        assert ann["num_lidar_pts"] > 0
    # scene -> samples: ordered, linked both ways, counted
    for scene in t["scene"]:
        chain, tok, prev = [], scene["first_sample_token"], ""
        while tok:
            s = ids["sample"][tok]
            assert s["prev"] == prev and s["scene_token"] == scene["token"]
            chain.append(s)
            prev, tok = tok, s["next"]
        assert chain[-1]["token"] == scene["last_sample_token"]
        assert len(chain) == scene["nbr_samples"] == 4
        assert [s["timestamp"] for s in chain] == sorted(s["timestamp"] for s in chain)
    # instances: first -> last through next links, consecutive samples of one scene
    for inst in t["instance"]:
        tok, n, prev_sample = inst["first_annotation_token"], 0, None
        while tok:
            ann = ids["sample_annotation"][tok]
            if prev_sample is not None:
                assert ids["sample"][prev_sample]["next"] == ann["sample_token"]
            prev_sample, last, tok, n = ann["sample_token"], tok, ann["next"], n + 1
        assert last == inst["last_annotation_token"] and n == inst["nbr_annotations"]
    # sample_data: one key frame per channel per sample, linked per channel
    for sample in t["sample"]:
        sds = [sd for sd in t["sample_data"] if sd["sample_token"] == sample["token"]]
        channels = [
            ids["sensor"][ids["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]][
                "channel"
            ]
            for sd in sds
        ]
        assert sorted(channels) == sorted((*CAMERA_NAMES, LIDAR_NAME))
    for sd in t["sample_data"]:
        if sd["next"]:
            assert ids["sample_data"][sd["next"]]["prev"] == sd["token"]
        assert (small_dataroot / sd["filename"]).is_file()


def test_map_expansion_has_the_devkit_layers(small_dataroot: Path) -> None:
    t = _tables(small_dataroot)
    for log in t["log"]:
        doc = json.loads(
            (small_dataroot / "maps" / "expansion" / f"{log['location']}.json").read_text()
        )
        nodes = {n["token"] for n in doc["node"]}
        polygons = {p["token"]: p for p in doc["polygon"]}
        lines = {ln["token"] for ln in doc["line"]}
        assert doc["version"] >= "1.3" and len(doc["canvas_edge"]) == 2
        assert doc["drivable_area"] and doc["lane_divider"] and doc["road_divider"]
        for area in doc["drivable_area"]:
            assert all(p in polygons for p in area["polygon_tokens"])
        for crossing in doc["ped_crossing"]:
            assert crossing["polygon_token"] in polygons
        for divider in doc["road_divider"] + doc["lane_divider"]:
            assert divider["line_token"] in lines
        assert all(n in nodes for p in polygons.values() for n in p["exterior_node_tokens"])
        xy = np.array([[n["x"], n["y"]] for n in doc["node"]])
        assert (xy > 0).all() and (xy < doc["canvas_edge"]).all()
        lanes = [*doc["lane"], *doc["lane_connector"]]
        assert doc["lane"] and all(lane["polygon_token"] in polygons for lane in lanes)
        assert set(doc["arcline_path_3"]) == {lane["token"] for lane in lanes}
        assert all(doc["arcline_path_3"][lane["token"]] for lane in lanes)
        for lane_token, links in doc["connectivity"].items():
            assert all(lane_token in doc["connectivity"][o]["incoming"] for o in links["outgoing"])
    for m in t["map"]:
        assert m["category"] == "semantic_prior" and (small_dataroot / m["filename"]).is_file()


def test_devkit_map_api_finds_the_ego_on_its_lane(small_dataroot: Path, tmp_path: Path) -> None:
    map_api = pytest.importorskip("nuscenes.map_expansion.map_api")
    geometry = pytest.importorskip("shapely.geometry")
    t = _tables(small_dataroot)
    ids = {name: {r["token"]: r for r in rows} for name, rows in t.items()}
    for log in t["log"]:
        # the devkit opens the four real locations only: the same file under a real name
        maps = tmp_path / log["location"] / "maps" / "expansion"
        maps.mkdir(parents=True)
        src = small_dataroot / "maps" / "expansion" / f"{log['location']}.json"
        (maps / "boston-seaport.json").write_text(src.read_text())
        nmap = map_api.NuScenesMap(dataroot=str(maps.parent.parent), map_name="boston-seaport")
        scene = next(s for s in t["scene"] if s["log_token"] == log["token"])
        token = scene["first_sample_token"]
        while token:
            sample = ids["sample"][token]
            lidar = next(
                sd for sd in t["sample_data"] if sd["sample_token"] == token and sd["is_key_frame"]
            )
            x, y = ids["ego_pose"][lidar["ego_pose_token"]]["translation"][:2]
            lane = nmap.get_closest_lane(x, y, radius=2.0)
            layer = "lane" if any(r["token"] == lane for r in nmap.lane) else "lane_connector"
            outline = nmap.extract_polygon(nmap.get(layer, lane)["polygon_token"])
            assert outline.contains(geometry.Point(x, y))  # inside the lane's polygon
            centre = np.array(nmap.discretize_lanes([lane], 0.1)[lane])[:, :2]
            assert np.linalg.norm(centre - (x, y), axis=1).min() < 0.15  # the ego drives on it
            token = sample["next"]


def test_devkit_loads_and_walks_the_dataroot(small_dataroot: Path) -> None:
    nuscenes = pytest.importorskip("nuscenes.nuscenes")
    nusc = nuscenes.NuScenes(version="v1.0-mini", dataroot=str(small_dataroot), verbose=False)
    n_boxes = 0
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            for ann in sample["anns"]:
                box = nusc.get_box(ann)
                assert box.wlh.shape == (3,)
            for channel in CAMERA_NAMES:
                path, boxes, intrinsic = nusc.get_sample_data(sample["data"][channel])
                assert Path(path).is_file() and intrinsic.shape == (3, 3)
                n_boxes += len(boxes)
            path, _, _ = nusc.get_sample_data(sample["data"][LIDAR_NAME])
            assert Path(path).is_file()
            token = sample["next"]
    assert n_boxes > 0


def test_hand_built_scene_without_images_gets_grey_pictures(tmp_path: Path) -> None:
    agent = AgentState(
        "a", "vehicle.car", (1.95, 4.62, 1.73), (5.0, 0.0, 0.865), 0.0, (1.0, 0.0), "vehicle.moving"
    )
    frames = [Frame(1_000_000 + 500_000 * i, (float(i), 0.0, 0.0), 0.0, [agent]) for i in range(2)]
    write_dataroot(
        tmp_path,
        "v1.0-mini",
        [SceneLog("hand", "synth-hand", "", frames, MapGeometry())],
        image_size=(32, 18),
    )
    t = _tables(tmp_path)
    cams = [sd for sd in t["sample_data"] if sd["fileformat"] == "jpg"]
    assert {(sd["width"], sd["height"]) for sd in cams} == {(32, 18)}
    assert len(t["sample_annotation"]) == 2 and t["instance"][0]["nbr_annotations"] == 2


def test_bad_attribute_is_rejected_with_its_name(tmp_path: Path) -> None:
    agent = AgentState(
        "a", "vehicle.car", (1.95, 4.62, 1.73), (5.0, 0.0, 0.865), 0.0, (0.0, 0.0), "vehicle.flying"
    )
    scene = SceneLog(
        "bad", "synth-bad", "", [Frame(0, (0.0, 0.0, 0.0), 0.0, [agent])], MapGeometry()
    )
    with pytest.raises(ValueError, match="vehicle.flying"):
        write_dataroot(tmp_path, "v1.0-mini", [scene])
