"""Model names for configs and the CLI: ``build_model("uniad_mini", dim=64)``."""

from __future__ import annotations

from typing import Any

from ma2t_pl.injection import EndToEndModel
from ma2t_pl.models.uniad_mini import UniADMini
from ma2t_pl.models.vad_mini import VADMini

MODELS: dict[str, type[EndToEndModel]] = {"uniad_mini": UniADMini, "vad_mini": VADMini}


def model_class(name: str, option: str = "model") -> type[EndToEndModel]:
    """The registered class ``name``; an unknown name is an error naming ``option``."""
    if name not in MODELS:
        raise ValueError(f"{option} must be one of {', '.join(sorted(MODELS))}, got {name!r}")
    return MODELS[name]


def build_model(name: str, **kwargs: Any) -> EndToEndModel:
    """The registered model ``name`` built with ``kwargs``."""
    return model_class(name)(**kwargs)
