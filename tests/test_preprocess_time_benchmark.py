"""``benchmarks/preprocess_time.py`` times real preprocessing and restores the map rasteriser."""

from __future__ import annotations

from benchmarks import preprocess_time
from datamodules import map_raster


def test_preprocess_benchmark_reports_seconds_and_restores_map_targets(small_dataroot, capsys):
    original = map_raster.map_targets
    result = preprocess_time.main(
        ["--dataroot", str(small_dataroot), "--version", "v1.0-mini", "--scenes", "2"]
    )
    assert map_raster.map_targets is original
    assert 0 < result["map_rasters_per_scene"] < result["seconds_per_scene"]
    assert result["seconds_per_scene_min"] <= result["seconds_per_scene"]
    assert "2 scenes x 2 rounds" in capsys.readouterr().out
