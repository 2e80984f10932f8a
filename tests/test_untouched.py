"""The bad-input tests' guard (``tests.untouched``) catches a changed, deleted or added file."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.untouched import untouched


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    (tmp_path / "root" / "maps").mkdir(parents=True)
    (tmp_path / "root" / "scene.json").write_text("[]")
    (tmp_path / "root" / "maps" / "a.png").write_bytes(b"\x89PNG")
    (tmp_path / "last.ckpt").write_bytes(b"weights")
    return tmp_path


@pytest.mark.parametrize(
    ("touch", "reported"),
    [
        (lambda t: (t / "root" / "maps" / "a.png").write_bytes(b"\x89PNH"), "changed ['"),
        (lambda t: (t / "root" / "scene.json").unlink(), "deleted ['"),
        (lambda t: (t / "root" / "maps" / "cache.pt").write_bytes(b""), "added ['"),
        (lambda t: (t / "last.ckpt").write_bytes(b"weights, half"), "changed ['"),
    ],
)
def test_a_touched_input_fails_the_block(tree: Path, touch, reported: str):
    guard = untouched(tree / "root", tree / "last.ckpt")
    with pytest.raises(AssertionError, match="the program touched its input") as err, guard:
        touch(tree)
    assert reported in str(err.value)


def test_reading_passes_and_an_empty_guard_is_refused(tree: Path):
    with untouched(tree / "root", tree / "last.ckpt"):
        (tree / "root" / "scene.json").read_text()
    with pytest.raises(AssertionError, match="nothing to hash"), untouched(tree / "missing"):
        pass
