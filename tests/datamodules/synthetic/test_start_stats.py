"""The standing / start counts of `ma2t data scenarios`, on hand-built scenes whose counts are
known: an ego that stands 3 s at a red light and then drives, and one that never stops."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datamodules.errors import DatasetFormatError
from datamodules.scene_files import can_bus_file
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.scenario_stats import scenario_stats, stats_table
from datamodules.synthetic.scene_types import CanPose, Frame, MapGeometry, SampleScenario, SceneLog
from datamodules.synthetic.start_stats import start_stats
from tests.untouched import untouched

VERSION = "v1.0-mini"
SPEED = 5.0  # m/s once the ego drives


def _scene(name: str, frames: int, stand_s: float, tagged_s: float) -> SceneLog:
    """Keyframes every 0.5 s; the ego stands until ``stand_s``, then drives at ``SPEED`` along
    +x. Keyframes before ``tagged_s`` wait for a red light, the others carry no tag; CAN bus
    messages every 0.1 s."""

    def x(t: float) -> float:
        return SPEED * max(t - stand_s, 0.0)

    out = []
    for k in range(frames):
        t = 0.5 * k
        red = t < tagged_s
        info = SampleScenario("traffic_signs", ["red_light"]) if red else SampleScenario()
        out.append(Frame(1_000_000 + 500_000 * k, (x(t), 0.0, 0.0), 0.0, scenario=info))
    can = [
        CanPose(1_000_000 + 100_000 * m, (x(0.1 * m), 0.0, 0.0), 0.0,
                (SPEED if 0.1 * m > stand_s + 1e-9 else 0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3)
        for m in range(5 * (frames - 1) + 1)
    ]  # fmt: skip
    return SceneLog(name, "loc-straight", "hand-built", out, MapGeometry(), can_bus=can)


def _write(root: Path) -> Path:
    write_dataroot(
        root,
        VERSION,
        [_scene("scene-0001", 16, stand_s=3.0, tagged_s=2.0), _scene("scene-0002", 10, -1, -1)],
        image_size=(16, 9),
    )
    return root


def test_an_ego_standing_3_s_then_driving_gives_the_known_counts(tmp_path: Path) -> None:
    stats = start_stats(_write(tmp_path), VERSION)
    # scene-0001: keyframes 0..9 have a full 3 s future; 0..6 (t <= 3 s) stand; all but the
    # first move 2.5 m or more within 3 s (keyframe 0 reaches t = 3 s, still at x = 0).
    # scene-0002: keyframes 0..3 have a full future, none stands.
    assert stats["keyframes"] == 10 + 4
    assert (stats["standing"], stats["starting"]) == (7, 6)
    # red light before t = 2 s: keyframes 0..3 stand, 1..3 start; 4..6 have no tag
    assert stats["by_tag"] == {
        "(none)": {"standing": 3, "starting": 3},
        "red_light": {"standing": 4, "starting": 3},
    }
    assert stats["by_ability"]["traffic_signs"] == {"standing": 4, "starting": 3}
    assert stats["by_ability"]["free"] == {"standing": 3, "starting": 3}
    assert stats["by_ability"]["merging"] == {"standing": 0, "starting": 0}


def test_ma2t_data_scenarios_reports_standing_and_starts(tmp_path: Path, capsys) -> None:
    from ma2t_pl.cli import main

    root = _write(tmp_path / "root")
    out = tmp_path / "s.json"
    main(["data", "scenarios", "--dataroot", str(root), "--version", VERSION, "--out", str(out)])
    assert json.loads(out.read_text())["standing"]["starting"] == 6
    printed = capsys.readouterr().out
    assert "| standing | 7 | 50.0 % |" in printed
    assert "| standing, then a start | 6 | 85.7 % |" in printed
    assert "| cause: red_light | 4 | 3 | 75.0 % |" in printed
    assert "below 0.3 m/s" in printed


def test_no_standing_keyframe_gives_no_start_share(tmp_path: Path) -> None:
    root = tmp_path / "root"
    write_dataroot(root, VERSION, [_scene("scene-0002", 10, -1, -1)], image_size=(16, 9))
    table = stats_table(scenario_stats(root, VERSION))
    assert "| standing, then a start | 0 | - |" in table
    assert "| ability: free | 0 | 0 | - |" in table


def test_a_dataroot_without_can_bus_files_names_the_file_expected(tmp_path: Path) -> None:
    root = _write(tmp_path)
    expected = can_bus_file(root, "scene-0002")
    expected.unlink()
    with untouched(root), pytest.raises(DatasetFormatError, match="missing CAN bus file") as err:
        scenario_stats(root, VERSION)
    assert str(expected) in str(err.value)


def test_a_keyframe_the_can_bus_does_not_reach_is_named(tmp_path: Path) -> None:
    root = _write(tmp_path)
    path = can_bus_file(root, "scene-0001")
    messages = json.loads(path.read_text())
    path.write_text(json.dumps([m for m in messages if m["utime"] < 2_000_000]))
    with pytest.raises(DatasetFormatError, match=r"scene-0001_pose\.json.* keyframe 3 "):
        start_stats(root, VERSION)


@pytest.mark.parametrize(("can_speed", "standing"), [(0.2, 4), (0.4, 0)])
def test_standing_is_read_from_the_can_bus_not_the_poses(
    tmp_path: Path, can_speed: float, standing: int
) -> None:
    """Poses that drive at 5 m/s under a CAN bus that says 0.2 (0.4) m/s: every keyframe stands
    and starts (none stands), so the speed is the CAN bus one the models read."""
    scene = _scene("scene-0001", 10, -1, -1)
    for m in scene.can_bus:
        m.velocity = (can_speed, 0.0, 0.0)
    write_dataroot(tmp_path, VERSION, [scene], image_size=(16, 9))
    stats = start_stats(tmp_path, VERSION)
    assert (stats["keyframes"], stats["standing"], stats["starting"]) == (4, standing, standing)
