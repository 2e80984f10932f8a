"""Whether a dataroot's waits end: keyframes where the expert ego stands, and the starts after.

A planner handed the CAN bus speed can copy it: at a keyframe where the ego stands, "stay put"
is right unless the wait ends within the planning horizon, and only the cameras tell when it
ends (the light turns green, the gap opens). Over the keyframes with a full horizon
(``PLAN_STEPS`` keyframes, 3 s at 2 Hz) this counts the *standing* ones (CAN bus speed below
``STANDING_SPEED_MPS``, read as the models read it) and, of those, the ones that *start* (the
expert ego's keyframe poses move more than ``START_DISTANCE_M`` within the horizon), by cause
tag and by ability of the synthetic expansion.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.errors import DatasetFormatError
from datamodules.nuscenes_reader import NuScenesTables
from datamodules.scene_files import can_bus_file, synthetic_file
from datamodules.spec import ABILITIES, KEYFRAME_HZ, PLAN_STEPS
from datamodules.targets import can_ego_status

STANDING_SPEED_MPS = 0.3  # below this CAN bus speed the ego stands
START_DISTANCE_M = 2.0  # a standing ego that moves farther within the horizon starts
NO_TAG = "(none)"  # the cause of a keyframe whose synthetic record lists no tag
FREE = "free"  # the ability of a keyframe no scenario decides


def _records(path: Path) -> dict[str, dict]:
    """A synthetic expansion file's per-sample records by sample token."""
    if not path.is_file():
        raise DatasetFormatError(
            f"missing synthetic expansion {str(path)!r}: the standing / start counts need each "
            "scene's cause tags and abilities"
        )
    return {rec["sample_token"]: rec for rec in json.loads(path.read_text("utf-8"))["samples"]}


def start_stats(dataroot: str | Path, version: str) -> dict[str, Any]:
    """Standing and starting keyframes of every scene, in all and by cause tag and ability."""
    tables = NuScenesTables(dataroot, version)
    keyframes = 0
    standing: Counter[str] = Counter()  # "" = all, "tag:<t>", "ability:<a>"
    starting: Counter[str] = Counter()
    for k, scene in enumerate(tables.scenes):
        can_path = can_bus_file(dataroot, scene["name"])
        inputs = tables.scene_inputs(k)
        if inputs.can_bus is None:
            raise DatasetFormatError(
                f"missing CAN bus file {str(can_path)!r}: the standing / start counts read the "
                f"ego speed of scene {scene['name']!r} from the CAN bus expansion"
            )
        records = _records(synthetic_file(dataroot, scene["name"]))
        position = inputs.ego2global[:, :2, 3]
        for i in range(len(position) - PLAN_STEPS):
            keyframes += 1
            status = can_ego_status(inputs.can_bus, int(inputs.timestamps[i]))
            if status is None:
                raise DatasetFormatError(
                    f"CAN bus file {str(can_path)!r} has no message shortly before keyframe {i} "
                    f"(timestamp {int(inputs.timestamps[i])})"
                )
            if status[0] >= STANDING_SPEED_MPS:
                continue
            rec = records[tables.scene_samples[k][i]]
            keys = ["", f"ability:{rec['ability'] or FREE}"]
            keys += [f"tag:{t}" for t in rec["tags"] or [NO_TAG]]
            standing.update(keys)
            moved = np.linalg.norm(position[i + 1 : i + 1 + PLAN_STEPS] - position[i], axis=1)
            if moved.max() > START_DISTANCE_M:
                starting.update(keys)

    def split(prefix: str, names: list[str]) -> dict[str, dict[str, int]]:
        return {
            n: {"standing": standing[prefix + n], "starting": starting[prefix + n]} for n in names
        }

    tags = sorted(key[4:] for key in standing if key.startswith("tag:"))
    return {
        "standing_speed_mps": STANDING_SPEED_MPS,
        "start_distance_m": START_DISTANCE_M,
        "horizon_s": PLAN_STEPS / KEYFRAME_HZ,
        "keyframes": keyframes,
        "standing": standing[""],
        "starting": starting[""],
        "by_tag": split("tag:", tags),
        "by_ability": split("ability:", [*ABILITIES, FREE]),
    }


def start_table(stats: dict[str, Any]) -> list[str]:
    """Markdown lines: the counts with their shares and a line saying what they mean."""
    n, stand = stats["keyframes"], stats["standing"]

    def share(count: int, total: int) -> str:
        return f"{100 * count / total:.1f} %" if total else "-"

    horizon = f"{stats['horizon_s']:g} s"
    lines = [
        f"Standing: the CAN bus speed at the keyframe is below {stats['standing_speed_mps']:g} "
        f"m/s; a start: a standing keyframe after which the expert ego moves more than "
        f"{stats['start_distance_m']:g} m within {horizon}. Counted over the keyframes with a "
        f"full {horizon} future; a start's share is of the standing keyframes, and a keyframe "
        "with several causes counts under each.",
        "",
        "| keyframes | count | share |",
        "|---|---|---|",
        f"| with a full {horizon} future | {n} | {share(n, n)} |",
        f"| standing | {stand} | {share(stand, n)} |",
        f"| standing, then a start | {stats['starting']} | {share(stats['starting'], stand)} |",
        "",
        "| standing keyframes by | standing | start | start share |",
        "|---|---|---|---|",
    ]
    for kind, key in (("cause", "by_tag"), ("ability", "by_ability")):
        lines += [
            f"| {kind}: {name} | {c['standing']} | {c['starting']} | "
            f"{share(c['starting'], c['standing'])} |"
            for name, c in stats[key].items()
        ]
    return lines
