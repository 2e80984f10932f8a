"""Each kind of broken dataroot fails with a DatasetFormatError naming the file and the problem,
and comes back unchanged (``tests.untouched``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from datamodules.datamodule import NuScenesDataModule
from datamodules.map_raster import load_map_expansion
from datamodules.nuscenes_reader import DatasetFormatError, NuScenesTables, safe_path
from tests.untouched import untouched


@pytest.fixture
def broken(dataroot, tmp_path) -> Path:
    return Path(shutil.copytree(dataroot, tmp_path / "root"))


def _edit(path: Path, change) -> None:
    rows = json.loads(path.read_text())
    change(rows)
    path.write_text(json.dumps(rows))


def test_missing_dataroot(tmp_path):
    with pytest.raises(DatasetFormatError, match="does not exist"):
        NuScenesTables(tmp_path / "nowhere", "v1.0-mini")


def test_missing_version_folder(broken):
    with untouched(broken), pytest.raises(DatasetFormatError, match="no version folder"):
        NuScenesTables(broken, "v1.0-trainval")


def test_missing_table_file(broken):
    (broken / "v1.0-mini" / "sample.json").unlink()
    with untouched(broken), pytest.raises(DatasetFormatError, match=r"missing .*sample\.json"):
        NuScenesTables(broken, "v1.0-mini")


def test_invalid_json(broken):
    (broken / "v1.0-mini" / "ego_pose.json").write_text("[{")
    with untouched(broken), pytest.raises(DatasetFormatError, match=r"ego_pose\.json: not valid"):
        NuScenesTables(broken, "v1.0-mini")


def test_missing_required_field(broken):
    _edit(broken / "v1.0-mini" / "ego_pose.json", lambda rows: rows[3].pop("translation"))
    message = r"ego_pose\.json: record 3 .*'translation'"
    with untouched(broken), pytest.raises(DatasetFormatError, match=message):
        NuScenesTables(broken, "v1.0-mini")


def test_reference_to_a_missing_token(broken):
    def change(rows):
        rows[0]["instance_token"] = "no-such-instance"

    _edit(broken / "v1.0-mini" / "sample_annotation.json", change)
    message = r"instance_token.*'no-such-instance'"
    with untouched(broken), pytest.raises(DatasetFormatError, match=message):
        NuScenesTables(broken, "v1.0-mini")


@pytest.mark.parametrize("name", ["../outside.jpg", "/etc/passwd", "samples/../../x.jpg"])
def test_file_names_outside_the_dataroot_are_refused(broken, name):
    with pytest.raises(DatasetFormatError, match="inside the dataroot"):
        safe_path(broken, name, "sample_data.json 'tok'")


def test_escaping_image_path_in_a_table_is_refused(broken):
    def change(rows):
        for r in rows:
            if r["filename"].endswith(".jpg"):
                r["filename"] = "../../etc/passwd"

    _edit(broken / "v1.0-mini" / "sample_data.json", change)
    with untouched(broken):
        tables = NuScenesTables(broken, "v1.0-mini")
        with pytest.raises(DatasetFormatError, match="must be a relative path inside the dataroot"):
            tables.cameras(tables.scene_samples[0][0])


def _first_image(root: Path) -> Path:
    return sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))[0]


@pytest.mark.parametrize("damage", ["truncate", "delete"])
def test_truncated_or_missing_image_fails_the_preprocessing(broken, tmp_path, damage):
    image = _first_image(broken)
    if damage == "truncate":
        image.write_bytes(image.read_bytes()[:40])
    else:
        image.unlink()
    dm = NuScenesDataModule(str(broken), "v1.0-mini", cache_dir=str(tmp_path / "c"), val_scenes=1)
    with untouched(broken), pytest.raises(DatasetFormatError, match=image.name):
        dm.prepare_data()


def test_missing_and_broken_map_expansion(broken):
    path = broken / "maps" / "expansion" / "loc-straight.json"
    tables = NuScenesTables(broken, "v1.0-mini")
    path.write_text(json.dumps({"node": [], "line": []}))
    with untouched(broken), pytest.raises(DatasetFormatError, match="missing layer list"):
        load_map_expansion(path)
    path.unlink()
    with untouched(broken), pytest.raises(DatasetFormatError, match="loc-straight"):
        tables.map_file("loc-straight")


def test_a_missing_dataroot_is_an_error_not_synthetic_data(tmp_path):
    # a mistyped path to real data must not quietly become 38 synthetic scenes
    missing = tmp_path / "nuscenes-typo"
    dm = NuScenesDataModule(str(missing), cache_dir=str(tmp_path / "c"))
    with pytest.raises(
        DatasetFormatError, match=r"data\.dataroot .*nuscenes-typo.* does not exist"
    ):
        dm.prepare_data()
    assert not missing.exists()


def test_generation_at_an_explicit_dataroot_only_when_asked(tmp_path):
    target = tmp_path / "made-here"
    dm = NuScenesDataModule(
        str(target), cache_dir=str(tmp_path / "c"), generate_if_missing=True,
        synthetic_scenes=1, image_size=(32, 18),
    )  # fmt: skip
    dm._ensure_dataroot()  # what prepare_data does first; the preprocessing is tested elsewhere
    assert len(json.loads((target / "v1.0-trainval" / "scene.json").read_text())) == 1
