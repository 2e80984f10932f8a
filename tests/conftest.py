"""Shared fixtures: a small generated dataroot, built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from datamodules.synthetic.generate import generate_dataroot

SMALL_IMAGE_SIZE = (64, 36)


@pytest.fixture(scope="session")
def small_dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic scenes of four samples each, as a nuScenes v1.0-mini dataroot."""
    out = tmp_path_factory.mktemp("synth") / "nuscenes"
    return generate_dataroot(
        out,
        scenes=2,
        seed=7,
        image_size=SMALL_IMAGE_SIZE,
        version="v1.0-mini",
        workers=1,
        samples_per_scene=4,
    )
