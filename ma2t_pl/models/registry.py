"""Model names for configs and the CLI: ``build_model("uniad_mini", dim=64)``."""

from __future__ import annotations

from typing import Any

from ma2t_pl.injection import EndToEndModel
from ma2t_pl.models.uniad_mini import UniADMini
from ma2t_pl.models.vad_mini import VADMini

MODELS: dict[str, type[EndToEndModel]] = {"uniad_mini": UniADMini, "vad_mini": VADMini}


def build_model(name: str, **kwargs: Any) -> EndToEndModel:
    """The registered model ``name`` built with ``kwargs``."""

    try:
        cls = MODELS[name]
    except KeyError:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(sorted(MODELS))}") from None
    return cls(**kwargs)
