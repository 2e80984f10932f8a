"""The per-scene files beside the tables: the CAN bus expansion and the synthetic expansion.

``can_bus/<scene>_pose.json`` (nuScenes' CAN bus expansion) gives the ego's speed,
accelerations and yaw rate between keyframes; ``synthetic/<scene>.json`` (written by the
synthetic world only) gives every sample's scenario labels: its ability, the next stop line and
what it demands, the ego's lead. Both are read strictly: anything malformed raises :class:`DatasetFormatError`
naming the file, the record and what was expected.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from datamodules.errors import DatasetFormatError
from datamodules.spec import ABILITIES, ABILITY_NONE, STOP_RULE_NAMES
from datamodules.targets import ScenarioLabels

CAN_FIELDS = ("utime", "vel", "accel", "rotation_rate")
SYNTHETIC_EXPANSION_VERSION = "1.0"
SCENARIO_FIELDS = ("sample_token", "ability", "stop_line", "stop_rule")


def synthetic_file(dataroot: str | Path, scene_name: str) -> Path:
    """Where the synthetic expansion keeps a scene's scenario record (per-sample ability,
    cause tags, light states, the next stop line and what it demands)."""
    return Path(dataroot) / "synthetic" / f"{scene_name}.json"


def load_scenario_labels(path: Path, sample_tokens: list[str]) -> ScenarioLabels:
    """The per-sample labels of a synthetic expansion file, in ``sample_tokens`` order."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetFormatError(
            f"synthetic expansion {str(path)!r} is not valid JSON: {err}"
        ) from err
    samples = doc.get("samples") if isinstance(doc, dict) else None
    if not isinstance(samples, list):
        raise DatasetFormatError(f"synthetic expansion {str(path)!r} needs a 'samples' list")
    by_token = {}
    for i, rec in enumerate(samples):
        missing = [f for f in SCENARIO_FIELDS if not isinstance(rec, dict) or f not in rec]
        if missing:
            raise DatasetFormatError(
                f"synthetic expansion {str(path)!r}, sample {i}: missing field(s) {', '.join(missing)}"
            )
        by_token[rec["sample_token"]] = (i, rec)
    n = len(sample_tokens)
    labels = ScenarioLabels(
        ability=np.full(n, ABILITY_NONE, np.int64),
        stop_line=np.zeros((n, 2, 2)),
        has_line=np.zeros(n, bool),
        stop_rule=np.zeros(n, np.int64),
        lead=np.zeros((n, 4)),
    )
    for k, tok in enumerate(sample_tokens):
        if tok not in by_token:
            raise DatasetFormatError(
                f"synthetic expansion {str(path)!r} has no record of sample {tok!r}"
            )
        i, rec = by_token[tok]
        where = f"synthetic expansion {str(path)!r}, sample {i}"
        if rec["ability"] not in ("", *ABILITIES):
            raise DatasetFormatError(
                f"{where}: ability must be '' or one of {', '.join(ABILITIES)}, got {rec['ability']!r}"
            )
        if rec["stop_rule"] not in STOP_RULE_NAMES:
            raise DatasetFormatError(
                f"{where}: stop_rule must be one of {', '.join(STOP_RULE_NAMES)}, got {rec['stop_rule']!r}"
            )
        labels.ability[k] = ABILITIES.index(rec["ability"]) if rec["ability"] else ABILITY_NONE
        labels.stop_rule[k] = STOP_RULE_NAMES.index(rec["stop_rule"])
        if rec["stop_line"] is not None:
            try:
                line = np.asarray(rec["stop_line"], dtype=np.float64).reshape(2, 2)
            except (TypeError, ValueError) as err:
                raise DatasetFormatError(
                    f"{where}: stop_line must be null or two (x, y) points ({err})"
                ) from err
            labels.stop_line[k], labels.has_line[k] = line, True
        if "lead" in rec:  # absent in expansions written before it: unlabelled
            labels.lead[k] = _lead_label(rec["lead"], where)
    return labels


def _lead_label(lead: object, where: str) -> np.ndarray:
    """``[labelled, present, gap, speed]`` of a sample's ``lead`` record (null: none)."""
    if lead is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    try:
        gap, speed = float(lead["gap"]), float(lead["speed"])  # type: ignore[index]
    except (TypeError, KeyError, ValueError) as err:
        raise DatasetFormatError(
            f"{where}: lead must be null or {{instance_token, gap, speed}} with numbers ({err!r})"
        ) from err
    if not (np.isfinite(gap) and np.isfinite(speed)):
        raise DatasetFormatError(f"{where}: lead gap and speed must be finite, got {gap}, {speed}")
    return np.array([1.0, 1.0, gap, speed])


def can_bus_file(dataroot: str | Path, scene_name: str) -> Path:
    """Where the nuScenes CAN bus expansion keeps a scene's pose messages."""
    return Path(dataroot) / "can_bus" / f"{scene_name}_pose.json"


def load_can_bus(path: Path) -> np.ndarray:
    """``[M, 5]`` (utime, speed, accel_long, accel_lat, yaw_rate) of a CAN bus pose file, in
    time order; the rates are the messages' ego-frame ``vel``, ``accel`` and ``rotation_rate``."""
    try:
        messages = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetFormatError(f"CAN bus file {str(path)!r} is not valid JSON: {err}") from err
    if not isinstance(messages, list) or not messages:
        raise DatasetFormatError(f"CAN bus file {str(path)!r} must hold a non-empty JSON list")
    rows = []
    for i, m in enumerate(messages):
        missing = [f for f in CAN_FIELDS if not isinstance(m, dict) or f not in m]
        if missing:
            raise DatasetFormatError(
                f"CAN bus file {str(path)!r}, message {i}: missing field(s) {', '.join(missing)}"
            )
        try:
            vel, acc, rate = (np.asarray(m[f], dtype=float) for f in CAN_FIELDS[1:])
            row = [float(int(m["utime"])), float(np.hypot(vel[0], vel[1])), acc[0], acc[1], rate[2]]
        except (TypeError, ValueError, IndexError) as err:
            raise DatasetFormatError(
                f"CAN bus file {str(path)!r}, message {i}: utime must be an integer and vel, "
                f"accel, rotation_rate lists of 3 numbers ({err})"
            ) from err
        if not np.isfinite(row).all():
            raise DatasetFormatError(f"CAN bus file {str(path)!r}, message {i}: non-finite value")
        rows.append(row)
    out = np.array(rows)
    return out[np.argsort(out[:, 0], kind="stable")]
