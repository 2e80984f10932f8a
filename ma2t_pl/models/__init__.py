"""Pure-torch end-to-end driving models (UniAD-mini, VAD-mini) and the parts they share."""

from ma2t_pl.models.registry import MODELS, build_model
from ma2t_pl.models.uniad_mini import UniADMini
from ma2t_pl.models.vad_mini import VADMini

__all__ = ["MODELS", "UniADMini", "VADMini", "build_model"]
