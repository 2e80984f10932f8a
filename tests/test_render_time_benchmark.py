"""``benchmarks/render_time.py`` times every stage of generating a scene and checks its options."""

from __future__ import annotations

import pytest

from benchmarks import render_time


def test_render_benchmark_reports_each_stage_per_scene(capsys) -> None:
    result = render_time.main(
        ["--scenes", "1", "--samples", "2", "--width", "64", "--height", "36"]
    )
    assert all(result[stage] > 0 for stage in render_time.STAGES)
    assert result["total"] == pytest.approx(sum(result[s] for s in render_time.STAGES))
    assert "1 scenes x 2 keyframes at 64x36" in capsys.readouterr().out


def test_render_benchmark_rejects_no_scenes(capsys) -> None:
    with pytest.raises(SystemExit):
        render_time.main(["--scenes", "0"])
    assert "--scenes and --samples must be >= 1" in capsys.readouterr().err
