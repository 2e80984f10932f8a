"""How much of a synthetic dataroot the cameras decide: shares of keyframes by cause and ability.

Reads the synthetic expansion files (``synthetic/<scene>.json``) of a dataroot. A keyframe is
*camera-decided* when a cause only the cameras show binds the expert ego over its next 3 s (a
light, a sign, a vehicle or pedestrian ahead or crossing:
:data:`~datamodules.synthetic.scenarios.CAMERA_TAGS`); the rest is free driving, which the ego
status and the road's curves decide. Whether the keyframes where the ego stands end in a start
(:mod:`~datamodules.synthetic.start_stats`) needs the tables and the CAN bus expansion too.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from datamodules.nuscenes_reader import DatasetFormatError
from datamodules.spec import ABILITIES, STOP_RULE_NAMES
from datamodules.synthetic.scenarios import CAMERA_TAGS
from datamodules.synthetic.start_stats import start_stats, start_table


def scenario_stats(dataroot: str | Path, version: str = "v1.0-trainval") -> dict[str, Any]:
    """Counts over every sample of every scene's synthetic expansion file, and the standing /
    start counts over the scenes of the ``version`` tables."""
    folder = Path(dataroot) / "synthetic"
    files = sorted(folder.glob("*.json")) if folder.is_dir() else []
    if not files:
        raise DatasetFormatError(
            f"{str(folder)!r} holds no synthetic expansion files: only dataroots written by "
            "`ma2t data generate` carry scenario labels"
        )
    samples, decided = 0, 0
    abilities: Counter[str] = Counter()
    tags: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    scenarios: Counter[str] = Counter()
    for path in files:
        doc = json.loads(path.read_text(encoding="utf-8"))
        scenarios.update(doc.get("scenarios", []))
        for rec in doc["samples"]:
            samples += 1
            decided += any(t in CAMERA_TAGS for t in rec["tags"])
            abilities[rec["ability"] or "free"] += 1
            tags.update(rec["tags"])
            rules[rec["stop_rule"]] += 1
    return {
        "scenes": len(files),
        "samples": samples,
        "camera_decided": decided,
        "camera_decided_share": decided / samples,
        "abilities": {name: abilities.get(name, 0) for name in (*ABILITIES, "free")},
        "tags": dict(sorted(tags.items())),
        "stop_rules": {name: rules.get(name, 0) for name in STOP_RULE_NAMES},
        "scenarios": dict(sorted(scenarios.items())),
        "standing": start_stats(dataroot, version),
    }


def stats_table(stats: dict[str, Any]) -> str:
    """The counts as a Markdown table (count and share of all keyframes)."""
    n = stats["samples"]

    def row(name: str, count: int) -> str:
        return f"| {name} | {count} | {100 * count / n:.1f} % |"

    lines = [
        f"{stats['scenes']} scenes, {n} keyframes",
        "",
        "| keyframes | count | share |",
        "|---|---|---|",
        row("decided by what only the cameras show", stats["camera_decided"]),
    ]
    lines += [row(f"ability: {k}", v) for k, v in stats["abilities"].items()]
    lines += [row(f"cause: {k}", v) for k, v in stats["tags"].items()]
    lines += [row(f"stop rule in force: {k}", v) for k, v in stats["stop_rules"].items()]
    lines += ["", "| scenario | scenes |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in stats["scenarios"].items()]
    lines += ["", *start_table(stats["standing"])]
    return "\n".join(lines)
