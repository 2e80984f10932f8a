"""``--model-arg KEY=VALUE`` of the studies and benchmarks: model constructor arguments."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import yaml


def parse_model_args(items: Iterable[str]) -> dict[str, Any]:
    """``["dim=16", "bev_size=[8, 8]"]`` -> constructor kwargs (values read as YAML)."""
    kwargs: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--model-arg expects KEY=VALUE, got {item!r}")
        kwargs[key] = yaml.safe_load(value)
    return kwargs
