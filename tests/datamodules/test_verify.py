"""``ma2t data verify``: every problem of a dataroot at once, with its file; exit 1 if any."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from datamodules.verify import verify_dataroot
from ma2t_pl.cli import main
from tests.untouched import untouched


def _verify(root: Path, capsys, *extra: str) -> tuple[int, list[str]]:
    with pytest.raises(SystemExit) as stop:
        main(["data", "verify", f"--dataroot={root}", "--version=v1.0-mini", *extra])
        raise SystemExit(0)
    return stop.value.code, capsys.readouterr().out.splitlines()


def test_a_sound_dataroot_passes_with_one_line(dataroot, capsys):
    with untouched(dataroot):
        code, lines = _verify(dataroot, capsys)
    assert code == 0
    assert lines == [
        f"{dataroot} (v1.0-mini): OK, 13 tables, 174 referenced files (147 images decoded)"
    ]  # 3 x 8 samples x (6 camera images + 1 lidar file), 3 map PNGs, 3 map expansions


@pytest.mark.parametrize("workers", ["1", "2"])
def test_two_faults_are_both_reported_with_their_files(dataroot, tmp_path, capsys, workers):
    root = Path(shutil.copytree(dataroot, tmp_path / "root"))
    image = sorted((root / "samples" / "CAM_BACK").glob("*.jpg"))[3]
    image.write_bytes(image.read_bytes()[:40])  # a truncated JPEG
    (root / "maps" / "expansion" / "loc-right.json").write_text('{"node": [')  # broken JSON
    with untouched(root):  # verify changes nothing
        code, lines = _verify(root, capsys, f"--workers={workers}")
    assert code == 1
    assert len(lines) == 3, lines
    assert f"samples/CAM_BACK/{image.name}: cannot be decoded" in lines[0]
    assert "loc-right.json" in lines[1] and "cannot be read as JSON" in lines[1]
    assert lines[2] == f"2 problem(s) in {root} (v1.0-mini)"


def test_table_problems_are_grouped_and_the_rest_still_checked(dataroot, tmp_path):
    root = Path(shutil.copytree(dataroot, tmp_path / "root"))
    (root / "v1.0-mini" / "visibility.json").unlink()
    path = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(path.read_text())
    for row in rows[:5]:
        row["ego_pose_token"] = "no-such-pose"
    rows[6]["filename"] = "../outside.jpg"
    rows[7].pop("width")
    path.write_text(json.dumps(rows))
    missing = root / rows[8]["filename"]
    missing.unlink()
    with untouched(root):
        report = verify_dataroot(root, "v1.0-mini")
    text = "\n".join(report.problems)
    assert len(report.problems) == 5, text
    assert "missing nuScenes table" in text and "visibility.json" in text
    assert "5 record(s) point with 'ego_pose_token' to ego_pose tokens" in text
    assert "'../outside.jpg' must be a relative path inside the dataroot" in text
    assert "1 record(s) lack width (record 7)" in text
    assert f"{rows[8]['filename']}: missing (named by sample_data.json record" in text


def test_a_missing_dataroot_is_one_problem(tmp_path):
    report = verify_dataroot(tmp_path / "nowhere", "v1.0-mini")
    assert not report.ok and len(report.problems) == 1 and "does not exist" in report.problems[0]
