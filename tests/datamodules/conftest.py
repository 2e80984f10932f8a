"""Fixtures of the datamodule tests: the constructed dataroot of ``constructed.py``."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.datamodules.constructed import write_scenes


@pytest.fixture(scope="session")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A read-only constructed dataroot (copy it before breaking it)."""
    return write_scenes(tmp_path_factory.mktemp("nuscenes") / "dataroot")
