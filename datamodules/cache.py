"""A content-keyed, pickle-free cache for preprocessed targets and resized images.

The key covers everything a cache folder is made from: the bytes of the dataroot's tables, map
expansion and CAN bus files, the size and modification time of every camera image the tables
point to (:func:`stat_digest`), every target setting, :data:`CACHE_FORMAT`,
:data:`PREPROCESS_VERSION` and the source of the target code; so any change rebuilds into a new
folder and a stale cache is never read. Every file is written to a temporary name in its final
folder and moved into place with ``os.replace``; the manifest is written last, so a folder without
one is an unfinished build and is not used. Arrays are ``.npz`` / ``.npy`` read with
``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

# Bump when the layout of the cached files changes.
CACHE_FORMAT = 1
# Bump whenever the preprocessing makes something else of the same dataroot: the targets, the
# image resizing, the arrays of a scene. The key hashes the source of nuscenes_reader.py,
# scene_files.py, samples.py (preprocess_scene), targets.py and map_raster.py itself, but not
# spec.py, rotations.py or the libraries they call, so a change there must bump this number.
PREPROCESS_VERSION = 1
MANIFEST = "manifest.json"


def default_cache_root() -> Path:
    """``$MA2T_CACHE`` if set, else ``~/.cache/ma2t-pl``."""
    env = os.environ.get("MA2T_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "ma2t-pl"


def files_digest(paths: Iterable[Path], root: Path) -> str:
    """sha256 over the names (relative to ``root``) and bytes of ``paths``, in sorted order."""
    h = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def stat_digest(names: Iterable[str], root: Path) -> str:
    """sha256 over the names of files under ``root`` with their size and modification time.

    The camera images are keyed this way, not by their bytes: one ``stat`` per image keeps the
    key cheap for a real dataroot (hundreds of thousands of JPEGs, tens of GB, read again at
    every start), and truncating, rewriting, replacing or deleting a file changes its size or
    mtime. What it misses is new bytes of the same size written under a restored mtime; a copy
    that keeps mtimes (``cp -p``, ``rsync -a``, ``shutil.copytree``) reuses the cache, one that
    does not rebuilds it.
    """
    h = hashlib.sha256()
    for name in sorted(names):
        try:
            st = os.stat(Path(root) / name)
            mark = f"{st.st_size}:{st.st_mtime_ns}"
        except OSError:  # missing or unreadable: the rebuild reports it with the file's name
            mark = "missing"
        h.update(f"{name}\0{mark}\0".encode())
    return h.hexdigest()


def cache_key(settings: Mapping[str, Any]) -> str:
    """A short stable hash of JSON-serialisable settings (always with CACHE_FORMAT and
    PREPROCESS_VERSION)."""
    versions = {"cache_format": CACHE_FORMAT, "preprocess_version": PREPROCESS_VERSION}
    text = json.dumps({**versions, **settings}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def memo_json(folder: Path, key: str, compute: Callable[[], Any]) -> Any:
    """``compute()``, kept as ``folder/key.json`` for the next call with the same ``key``.

    For values that are a pure function of what ``key`` hashes (the camera file list of a set
    of table bytes), so a kept value can never be stale.
    """
    path = Path(folder) / f"{key}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        pass
    value = compute()
    atomic_write_bytes(path, json.dumps(value).encode())
    return value


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    for name, arr in arrays.items():
        if np.asarray(arr).dtype == object:
            raise TypeError(f"cache array {name!r} has dtype object, which would need pickle")
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def save_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def write_manifest(folder: Path, manifest: Mapping[str, Any]) -> None:
    atomic_write_bytes(Path(folder) / MANIFEST, json.dumps(manifest, indent=1).encode())


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The manifest of a finished cache folder, or None if the build never finished."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    return json.loads(path.read_text())
