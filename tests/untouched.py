"""``untouched(*paths)``: what a bad-input test hands the program comes back byte for byte.

Wrap the call that gets the bad input::

    with untouched(dataroot, checkpoint):
        assert console_main([...]) == 2

Every file under the given files and folders is hashed before and after; the block fails if a
file changed, was deleted or was added there (a program refusing its input writes nothing into
the dataroot or the checkpoint folder it was given).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def snapshot(paths: tuple[Path, ...]) -> dict[Path, str]:
    """SHA-256 of every file at or under ``paths`` (a missing path has no entry)."""
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files.extend(p for p in path.rglob("*") if p.is_file())
        elif path.is_file():
            files.append(path)
    return {f: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(set(files))}


@contextmanager
def untouched(*paths: Path) -> Iterator[None]:
    before = snapshot(paths)
    assert before, f"untouched: nothing to hash under {[str(p) for p in paths]}"
    yield
    after = snapshot(paths)
    changed = sorted(str(f) for f in before.keys() & after.keys() if before[f] != after[f])
    deleted = sorted(str(f) for f in before.keys() - after.keys())
    added = sorted(str(f) for f in after.keys() - before.keys())
    assert not (changed or deleted or added), (
        f"the program touched its input: changed {changed[:5]}, deleted {deleted[:5]}, "
        f"added {added[:5]}"
    )
