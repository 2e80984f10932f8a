"""A checkpoint rebuilds its own model: the arguments the model was built with travel in it.

An ``ego_status: bev`` VAD-mini evaluated with the default config (``ego_status: planner``)
used to fail on missing and unexpected weights; the checkpoint now says what it holds.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from datamodules.spec import BEVGrid
from ma2t_pl.checkpoints import (
    MODEL_CLASS_KEY,
    MODEL_INIT_KEY,
    class_path,
    load_checkpoint,
    load_model,
    recorded_init_args,
)
from ma2t_pl.lightning_module import DrivingModule
from ma2t_pl.models import UniADMini, VADMini

TINY = {"dim": 16, "bev_size": (8, 8), "num_queries": 8, "num_map_queries": 4}


def save_like_lightning(model: VADMini | UniADMini, path: Path) -> Path:
    """What Lightning writes for a DrivingModule: its state_dict plus the module's hook."""
    module = DrivingModule(model)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_a_model_records_the_arguments_it_was_built_with():
    model = VADMini(**TINY, ego_status="bev")
    args = model.init_args
    assert args["ego_status"] == "bev" and args["dim"] == 16 and args["modes"] == 6  # a default


def test_a_subclass_records_its_own_call_not_its_parents():
    class Wider(VADMini):
        def __init__(self, width: int = 16, **kwargs) -> None:
            super().__init__(dim=width, **kwargs)

    model = Wider(width=8, bev_size=(4, 4))
    assert model.init_args == {"width": 8, "bev_size": (4, 4)}


def test_the_checkpoint_rebuilds_a_non_default_model_without_any_config(tmp_path: Path):
    torch.manual_seed(0)
    model = VADMini(**TINY, ego_status="bev")
    ckpt = save_like_lightning(model, tmp_path / "bev.ckpt")
    assert load_checkpoint(ckpt)[MODEL_INIT_KEY]["args"]["ego_status"] == "bev"  # weights_only
    loaded = load_model(ckpt)
    assert isinstance(loaded, VADMini) and loaded.ego_status == "bev"
    assert same_weights(loaded, model)


def test_a_config_that_disagrees_is_named_and_the_checkpoint_wins(tmp_path: Path):
    model = VADMini(**TINY, ego_status="bev")
    ckpt = save_like_lightning(model, tmp_path / "bev.ckpt")
    config_args = {**TINY, "bev_size": [8, 8], "ego_status": "planner"}  # YAML gives lists
    with pytest.warns(UserWarning, match=r"ego_status='bev', the config says 'planner'") as seen:
        loaded = load_model(ckpt, class_path(VADMini), config_args)
    assert not any("bev_size" in str(w.message) for w in seen)  # [8, 8] == (8, 8)
    assert loaded.ego_status == "bev" and same_weights(loaded, model)


def test_an_agreeing_config_loads_without_a_warning(tmp_path: Path):
    model = UniADMini(**TINY)
    ckpt = save_like_lightning(model, tmp_path / "u.ckpt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = load_model(ckpt, class_path(UniADMini), {**TINY, "bev_size": [8, 8]})
    assert same_weights(loaded, model)


def test_an_older_checkpoint_without_arguments_says_to_pass_its_config(tmp_path: Path):
    model = VADMini(**TINY, ego_status="bev")
    ckpt = tmp_path / "old.ckpt"
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, MODEL_CLASS_KEY: class_path(model)}, ckpt)
    with pytest.raises(
        ValueError, match=r"does not fit .* \(--config\) the checkpoint was trained with"
    ):
        load_model(ckpt, class_path(VADMini), {**TINY, "ego_status": "planner"})
    assert load_model(ckpt, class_path(VADMini), {**TINY, "ego_status": "bev"}).ego_status == "bev"


def test_an_object_argument_is_listed_when_it_is_not_the_default():
    custom = BEVGrid(x_min=-16.0, x_max=16.0, y_min=-16.0, y_max=16.0, resolution=1.0)
    recorded = recorded_init_args(VADMini(**TINY, grid=custom))
    assert recorded["unrecorded"] == ["grid"] and "grid" not in recorded["args"]
    assert recorded_init_args(VADMini(**TINY))["unrecorded"] == []  # the default grid is rebuilt


def test_an_unrecorded_object_argument_warns_when_no_config_gives_it(tmp_path: Path):
    custom = BEVGrid(x_min=-16.0, x_max=16.0, y_min=-16.0, y_max=16.0, resolution=1.0)
    ckpt = save_like_lightning(VADMini(**TINY, grid=custom), tmp_path / "grid.ckpt")
    with pytest.warns(UserWarning, match=r"could not record the model's \['grid'\]"):
        load_model(ckpt)
