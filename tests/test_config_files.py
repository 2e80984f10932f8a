"""The configs ship inside the package: found through importlib.resources, listed in pyproject."""

from __future__ import annotations

import fnmatch
from pathlib import Path

import pytest

from ma2t_pl.config_files import config_file, config_names, configs_dir, load_config
from ma2t_pl.experiments.jobs import METHODS, TrainJob
from ma2t_pl.experiments.presets import get_preset
from ma2t_pl.models.registry import MODELS

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ma2t_pl"


def test_every_method_config_is_a_package_resource():
    folder = Path(str(configs_dir()))
    assert folder.resolve() == (PACKAGE / "configs").resolve()  # inside the package, not beside it
    for method in METHODS:
        for model in MODELS:
            job = TrainJob("job", method, model, 0, get_preset("tiny").vanilla)
            assert job.base_config.is_file()
            section = load_config(f"{method}_{model}")["model"]["model"]
            assert section["class_path"].rsplit(".", 1)[-1] == MODELS[model].__name__


def test_pyproject_ships_every_config_as_package_data():
    tomllib = pytest.importorskip("tomllib")
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert any(fnmatch.fnmatch("ma2t_pl", p) for p in setuptools["packages"]["find"]["include"])
    patterns = setuptools["package-data"]["ma2t_pl"]
    names = config_names()
    assert names, "no configs found"
    for name in names:
        relative = f"configs/{name}.yaml"
        assert any(fnmatch.fnmatch(relative, p) for p in patterns), f"{relative} is not shipped"


def test_the_checkouts_configs_folder_is_the_package_data():
    assert (REPO / "configs").resolve() == (PACKAGE / "configs").resolve()
    assert sorted(p.stem for p in (REPO / "configs").glob("*.yaml")) == config_names()


def test_unknown_config_lists_the_shipped_ones():
    with pytest.raises(
        FileNotFoundError, match=r"no config ma2t_lidar\.yaml .*known: .*ma2t_uniad_mini"
    ):
        config_file("ma2t_lidar")
