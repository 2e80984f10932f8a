"""The LightningCLI configs shipped in the package: ``ma2t_pl/configs/*.yaml``.

One copy, found through :mod:`importlib.resources`, so an installed package (editable or not)
reads the same files; in a checkout ``configs/`` links to that folder, for
``ma2t fit --config configs/<name>.yaml``.
"""

from __future__ import annotations

from importlib.resources import files
from typing import TYPE_CHECKING, Any

import yaml

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

PACKAGE = "ma2t_pl"
FOLDER = "configs"


def configs_dir() -> Traversable:
    """The folder of the shipped configs."""
    return files(PACKAGE) / FOLDER


def config_names() -> list[str]:
    """The shipped configs' names (file names without ``.yaml``), sorted."""
    return sorted(
        p.name.removesuffix(".yaml") for p in configs_dir().iterdir() if p.name.endswith(".yaml")
    )


def config_file(name: str) -> Traversable:
    """The shipped config ``<name>.yaml``; an unknown name is an error that lists the known."""
    path = configs_dir() / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(
            f"no config {name}.yaml among the shipped configs in {configs_dir()}; "
            f"known: {', '.join(config_names())}"
        )
    return path


def load_config(name: str) -> dict[str, Any]:
    """The shipped config ``<name>.yaml`` as a mapping."""
    data = yaml.safe_load(config_file(name).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"config {name}.yaml: expected a YAML mapping at the top level")
    return data
