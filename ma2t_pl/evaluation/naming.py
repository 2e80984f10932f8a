"""Row names of evaluated checkpoints: the run folder a checkpoint was written in."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def run_name(checkpoint: Path) -> str:
    """``runs/<name>/checkpoints/last.ckpt`` -> ``<name>``; otherwise the file's stem."""
    checkpoint = Path(checkpoint)
    if checkpoint.parent.name == "checkpoints" and checkpoint.parent.parent.name:
        return checkpoint.parent.parent.name
    return checkpoint.stem


def unique_names(checkpoints: Sequence[Path]) -> list[str]:
    """Run names, with ``-2``, ``-3``... where two checkpoints share one."""
    names: list[str] = []
    for ckpt in checkpoints:
        name, k = run_name(ckpt), 2
        while name in names:
            name, k = f"{run_name(ckpt)}-{k}", k + 1
        names.append(name)
    return names
