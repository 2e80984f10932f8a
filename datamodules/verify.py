"""``ma2t data verify``: check every file a dataroot's tables reference and report every problem.

The reader (:mod:`datamodules.nuscenes_reader`) stops at the first problem, which is right for a
training run but slow for mending a dataroot. :func:`verify_dataroot` goes through all of it and
collects what is wrong: each of the 13 tables present, a JSON list of records with the fields the
reader uses, every token reference resolved; every file ``sample_data.json`` and ``map.json``
name inside the dataroot and present, images decodable at the size ``sample_data.json`` gives;
the map expansion of every log location and every CAN bus pose file that exists readable by the
same functions the preprocessing uses. It changes nothing in the dataroot.

:func:`camera_files` (the key-frame camera images the preprocessing reads) is also what the
cache key stats (:mod:`datamodules.cache`).
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from PIL import Image
from tqdm import tqdm

from datamodules.map_raster import load_map_expansion
from datamodules.nuscenes_reader import (
    _REFERENCES,
    REQUIRED_FIELDS,
    TABLES,
    DatasetFormatError,
    read_table,
    safe_path,
)
from datamodules.scene_files import can_bus_file, load_can_bus
from datamodules.spec import CAMERA_NAMES

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def _str(value: Any) -> str | None:
    return value if isinstance(value, str) else None


def camera_files(dataroot: str | Path, version: str) -> list[str]:
    """The file names, as ``sample_data.json`` gives them, of the key-frame images of the six
    cameras: the images the preprocessing reads. Records the reader would refuse are skipped
    (it reports them when the cache is built)."""
    table_dir = Path(dataroot) / version
    records = {name: read_table(table_dir, name) for name in ("sensor", "calibrated_sensor")}
    channel = {
        _str(r.get("token")): _str(r.get("channel"))
        for r in records["sensor"]
        if isinstance(r, dict)
    }
    camera_of = {
        _str(r.get("token")): channel.get(_str(r.get("sensor_token")))
        for r in records["calibrated_sensor"]
        if isinstance(r, dict)
    }
    return sorted(
        {
            sd["filename"]
            for sd in read_table(table_dir, "sample_data")
            if isinstance(sd, dict)
            and sd.get("is_key_frame")
            and isinstance(sd.get("filename"), str)
            and camera_of.get(_str(sd.get("calibrated_sensor_token"))) in CAMERA_NAMES
        }
    )


@dataclass
class Report:
    """What :func:`verify_dataroot` found: every problem, one line each naming its file."""

    dataroot: Path
    version: str
    problems: list[str] = field(default_factory=list)
    tables: int = 0
    files: int = 0
    images: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        where = f"{self.dataroot} ({self.version})"
        if self.problems:
            return f"{len(self.problems)} problem(s) in {where}"
        return (
            f"{where}: OK, {self.tables} tables, {self.files} referenced files "
            f"({self.images} images decoded)"
        )


@dataclass(frozen=True)
class _FileCheck:
    name: str  # as the table gives it
    kind: str  # "image", "file", "map_expansion" or "can_bus"
    source: str  # the record that names it
    size: tuple[int, int] | None = None  # expected (width, height) of an image


def _check_file(root: Path, check: _FileCheck) -> str | None:
    """The problem with one referenced file, or None."""
    try:
        path = safe_path(root, check.name, check.source)
    except DatasetFormatError as err:
        return str(err)
    if check.kind == "map_expansion":
        try:
            load_map_expansion(path)
        except DatasetFormatError as err:
            return str(err)
        return None
    if check.kind == "can_bus":
        try:
            load_can_bus(path)
        except DatasetFormatError as err:
            return str(err)
        return None
    if not path.is_file():
        return f"{check.name}: missing (named by {check.source})"
    if check.kind != "image":
        return None
    try:
        with Image.open(path) as img:
            img.load()
            size = img.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as err:
        return f"{check.name}: cannot be decoded as an image ({err})"
    if check.size is not None and size != check.size:
        return (
            f"{check.name}: is {size[0]} x {size[1]} but {check.source} says "
            f"{check.size[0]} x {check.size[1]}"
        )
    return None


def _check_chunk(root: Path, checks: list[_FileCheck]) -> list[str | None]:
    return [_check_file(root, c) for c in checks]


def _grouped(found: dict[tuple[str, ...], list[str]], describe) -> Iterable[str]:
    """One line per kind of problem: how many records have it and the first few of them."""
    for key, examples in found.items():
        first = ", ".join(examples[:3]) + (", ..." if len(examples) > 3 else "")
        yield describe(*key, len(examples), first)


def _check_tables(table_dir: Path, report: Report) -> dict[str, list[dict]]:
    tables: dict[str, list[dict]] = {}
    for name in TABLES:
        try:
            rows = read_table(table_dir, name)
        except DatasetFormatError as err:
            report.problems.append(str(err))
            continue
        report.tables += 1
        missing: dict[tuple[str, ...], list[str]] = {}
        for k, row in enumerate(rows):
            if not isinstance(row, dict):
                missing.setdefault(("(a JSON object)",), []).append(f"record {k}")
                continue
            for fld in REQUIRED_FIELDS[name]:
                if fld not in row:
                    missing.setdefault((fld,), []).append(f"record {k}")
        report.problems.extend(
            _grouped(
                missing,
                lambda fld, n, first, name=name: (
                    f"{table_dir / name}.json: {n} record(s) lack {fld} ({first})"
                ),
            )
        )
        tables[name] = [r for r in rows if isinstance(r, dict) and "token" in r]
    return tables


def _check_references(table_dir: Path, tables: dict[str, list[dict]], report: Report) -> None:
    known = {name: {_str(r["token"]) for r in rows} for name, rows in tables.items()}
    dangling: dict[tuple[str, ...], list[str]] = {}
    for table, fld, target, may_be_empty in (*_REFERENCES, ("map", "log_tokens", "log", False)):
        if table not in tables or target not in known:
            continue  # the missing table is reported already
        for row in tables[table]:
            if fld not in row:
                continue  # reported as a missing field
            values = row[fld] if isinstance(row[fld], list) else [row[fld]]
            for tok in values:
                if tok == "" and may_be_empty:
                    continue
                if not isinstance(tok, str) or tok not in known[target]:
                    dangling.setdefault((table, fld, target), []).append(repr(tok))
    report.problems.extend(
        _grouped(
            dangling,
            lambda table, fld, target, n, first: (
                f"{table_dir / table}.json: {n} record(s) point with {fld!r} to {target} "
                f"tokens that {target}.json lacks ({first})"
            ),
        )
    )


def _file_checks(root: Path, tables: dict[str, list[dict]]) -> list[_FileCheck]:
    checks: dict[str, _FileCheck] = {}
    for sd in tables.get("sample_data", []):
        name = sd.get("filename")
        if not isinstance(name, str):
            continue
        width, height = sd.get("width"), sd.get("height")
        size = (width, height) if isinstance(width, int) and isinstance(height, int) else None
        kind = "image" if name.lower().endswith(IMAGE_SUFFIXES) else "file"
        source = f"sample_data.json record {sd['token']!r}"
        checks.setdefault(name, _FileCheck(name, kind, source, size))
    for rec in tables.get("map", []):
        name = rec.get("filename")
        if isinstance(name, str):
            kind = "image" if name.lower().endswith(IMAGE_SUFFIXES) else "file"
            checks.setdefault(name, _FileCheck(name, kind, f"map.json record {rec['token']!r}"))
    for log in tables.get("log", []):
        location = _str(log.get("location"))
        if location:
            name = f"maps/expansion/{location}.json"
            source = f"log.json record {log['token']!r} (location {location!r})"
            checks.setdefault(name, _FileCheck(name, "map_expansion", source))
    for scene in tables.get("scene", []):
        scene_name = _str(scene.get("name"))
        if scene_name and can_bus_file(root, scene_name).is_file():  # optional, as in nuScenes
            name = str(can_bus_file(root, scene_name).relative_to(root))
            checks.setdefault(name, _FileCheck(name, "can_bus", f"scene {scene_name!r}"))
    return list(checks.values())


def verify_dataroot(dataroot: str | Path, version: str, workers: int = 1) -> Report:
    """Check a dataroot as described in the module docstring; ``workers`` processes decode."""
    root = Path(dataroot)
    report = Report(root, version)
    if not root.is_dir():
        report.problems.append(f"dataroot {str(root)!r} does not exist")
        return report
    table_dir = root / version
    if not table_dir.is_dir():
        report.problems.append(
            f"dataroot {str(root)!r} has no version folder {version!r} "
            f"(expected {str(table_dir)!r} holding the nuScenes JSON tables)"
        )
        return report
    tables = _check_tables(table_dir, report)
    _check_references(table_dir, tables, report)
    checks = _file_checks(root, tables)
    chunks = [checks[i : i + 64] for i in range(0, len(checks), 64)]
    progress = tqdm(total=len(checks), desc="verifying files", unit="file", disable=None)
    with ProcessPoolExecutor(workers) if workers > 1 else _InProcess() as pool:
        results = pool.map(_check_chunk, [root] * len(chunks), chunks)
        for chunk, found in zip(chunks, results, strict=True):
            report.problems.extend(p for p in found if p is not None)
            progress.update(len(chunk))
    progress.close()
    report.files = len(checks)
    report.images = sum(c.kind == "image" for c in checks)
    return report


class _InProcess:
    """The executor interface of one process (no pool to start for ``workers=1``)."""

    def __enter__(self) -> _InProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def map(self, fn, *iterables):
        return map(fn, *iterables)
