"""The target cache: hits, rebuilds on any changed input, atomic writes, no pickles."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from datamodules import cache
from datamodules.datamodule import NuScenesDataModule
from datamodules.spec import BEVGrid


def _dm(root: Path, cache_dir: Path, **kw) -> NuScenesDataModule:
    return NuScenesDataModule(str(root), "v1.0-mini", cache_dir=str(cache_dir), val_scenes=1, **kw)


@pytest.fixture(scope="module")
def built(dataroot, tmp_path_factory) -> tuple[Path, Path]:
    cache_dir = tmp_path_factory.mktemp("cache")
    return cache_dir, _dm(dataroot, cache_dir).build_cache()


def test_hit_reuses_the_files(dataroot, built):
    cache_dir, folder = built
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert _dm(dataroot, cache_dir).build_cache() == folder
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before
    assert set(before) == {"manifest.json"} | {
        f"scene_{i:04d}{s}" for i in range(3) for s in (".npz", "_img.npy")
    }


@pytest.mark.parametrize(
    "setting", [{"image_size": (16, 9)}, {"bev_grid": BEVGrid(resolution=2.0)}]
)
def test_changed_setting_gets_a_new_folder(dataroot, built, setting):
    cache_dir, folder = built
    assert _dm(dataroot, cache_dir, **setting).cache_folder() != folder


def test_changed_table_or_map_content_gets_a_new_folder(dataroot, built, tmp_path):
    cache_dir, folder = built
    root = Path(shutil.copytree(dataroot, tmp_path / "root"))
    assert _dm(root, cache_dir).cache_folder() == folder  # same content, other place
    scene = root / "v1.0-mini" / "scene.json"
    rows = json.loads(scene.read_text())
    rows[0]["description"] = "changed"
    scene.write_text(json.dumps(rows))
    changed_tables = _dm(root, cache_dir).cache_folder()
    assert changed_tables != folder
    (root / "maps" / "expansion" / "loc-left.json").write_text("{}")
    changed_maps = _dm(root, cache_dir).cache_folder()
    assert changed_maps not in (folder, changed_tables)
    # a CAN bus file appearing changes the ego status, so the targets
    (root / "can_bus").mkdir()
    (root / "can_bus" / "scene-0001_pose.json").write_text("[]")
    assert _dm(root, cache_dir).cache_folder() not in (folder, changed_tables, changed_maps)


def test_unfinished_build_is_not_read(dataroot, built, tmp_path):
    _, folder = built
    half = Path(shutil.copytree(folder, tmp_path / "half"))
    (half / cache.MANIFEST).unlink()
    assert cache.read_manifest(half) is None
    assert cache.read_manifest(folder)["scenes"][0]["samples"] == 8


def test_atomic_write_keeps_the_old_file_when_the_move_fails(tmp_path, monkeypatch):
    path = tmp_path / "a.npy"
    cache.save_npy(path, np.arange(3))

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        cache.save_npy(path, np.arange(5))
    monkeypatch.undo()
    np.testing.assert_array_equal(np.load(path, allow_pickle=False), np.arange(3))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temp file left behind


def test_cache_holds_no_pickles(built, tmp_path):
    _, folder = built
    for path in folder.glob("*.npz"):
        for value in cache.load_npz(path).values():  # allow_pickle=False inside
            assert value.dtype != object
    for path in folder.glob("*.npy"):
        assert np.load(path, mmap_mode="r", allow_pickle=False).dtype == np.uint8
    with pytest.raises(TypeError, match="pickle"):
        cache.save_npz(tmp_path / "x.npz", {"bad": np.array([{}], dtype=object)})
