"""The cache key covers every input of the preprocessing, the camera images included (issue 24).

Each test changes one input of a copy of the constructed dataroot (``shutil.copytree`` keeps the
files' mtimes, so an untouched copy has the original's key) and checks that the cache folder
changes; an unchanged dataroot reuses its cache, and a cache built before an image was
truncated is not read: the rebuild names the broken file.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from datamodules import cache
from datamodules.datamodule import NuScenesDataModule
from datamodules.nuscenes_reader import DatasetFormatError
from datamodules.verify import camera_files
from tests.untouched import untouched


def _dm(root: Path, cache_dir: Path) -> NuScenesDataModule:
    return NuScenesDataModule(str(root), "v1.0-mini", cache_dir=str(cache_dir), val_scenes=1)


@pytest.fixture(scope="module")
def built(dataroot, tmp_path_factory) -> tuple[Path, Path]:
    cache_dir = tmp_path_factory.mktemp("cache")
    return cache_dir, _dm(dataroot, cache_dir).build_cache()


@pytest.fixture
def root(dataroot, built, tmp_path) -> Path:
    """A copy of the dataroot with the original's key (the mtimes are copied too)."""
    copy = Path(shutil.copytree(dataroot, tmp_path / "root"))
    assert _dm(copy, built[0]).cache_folder() == built[1]
    return copy


def _image(root: Path) -> Path:
    return sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))[0]


def test_an_unchanged_dataroot_reuses_the_cache(root, built):
    cache_dir, folder = built
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert _dm(root, cache_dir).build_cache() == folder
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before


def test_the_key_stats_the_key_frame_images_of_the_six_cameras(root):
    names = camera_files(root, "v1.0-mini")
    assert len(names) == 3 * 8 * 6  # scenes x samples x cameras, no lidar file
    assert all(n.startswith("samples/CAM_") and n.endswith(".jpg") for n in names)


def _change_table(root: Path) -> None:
    path = root / "v1.0-mini" / "scene.json"
    rows = json.loads(path.read_text())
    rows[0]["description"] = "changed"
    path.write_text(json.dumps(rows))


def _change_map(root: Path) -> None:
    path = root / "maps" / "expansion" / "loc-left.json"
    path.write_text(path.read_text() + " ")


def _add_scenario_labels(root: Path) -> None:
    path = root / "synthetic" / "labels.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text("{}")


def _truncate_image(root: Path) -> None:
    image = _image(root)
    image.write_bytes(image.read_bytes()[:40])


def _rewrite_image_same_size(root: Path) -> None:
    image = _image(root)
    data = bytearray(image.read_bytes())
    data[-10] ^= 0xFF
    image.write_bytes(bytes(data))
    os.utime(image, ns=(image.stat().st_atime_ns, image.stat().st_mtime_ns + 10**9))


def _touch_image(root: Path) -> None:
    image = _image(root)
    st = image.stat()
    os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def _delete_image(root: Path) -> None:
    _image(root).unlink()


@pytest.mark.parametrize(
    "change",
    [_change_table, _change_map, _add_scenario_labels, _truncate_image, _rewrite_image_same_size,
     _touch_image, _delete_image],
)  # fmt: skip
def test_each_changed_input_gets_a_new_folder(root, built, change):
    cache_dir, folder = built
    change(root)
    assert _dm(root, cache_dir).cache_folder() != folder


def test_the_preprocessing_version_is_in_the_key(root, built, monkeypatch):
    cache_dir, folder = built
    monkeypatch.setattr(cache, "PREPROCESS_VERSION", cache.PREPROCESS_VERSION + 1)
    assert _dm(root, cache_dir).cache_folder() != folder


def test_a_truncated_image_is_not_hidden_by_the_cache_built_before(root, built):
    # issue 24: the cache was built from intact images; fit used to train on them, rc 0
    cache_dir, folder = built
    _truncate_image(root)
    dm = _dm(root, cache_dir)
    with untouched(root), pytest.raises(DatasetFormatError, match=_image(root).name):
        dm.prepare_data()
    assert cache.read_manifest(dm.cache_folder()) is None  # nothing half-built is taken
    assert cache.read_manifest(folder) is not None  # the intact dataroot's cache is kept


def test_the_image_list_is_kept_per_table_digest(root, tmp_path):
    cache_dir = tmp_path / "cache"

    def lists() -> list[Path]:
        _dm(root, cache_dir).cache_folder()
        return sorted((cache_dir / "camera_files").glob("*.json"))

    assert len(lists()) == 1 and len(lists()) == 1  # computed once, then read
    assert json.loads(lists()[0].read_text()) == camera_files(root, "v1.0-mini")
    _change_table(root)
    assert len(lists()) == 2
