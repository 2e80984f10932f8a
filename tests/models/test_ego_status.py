"""``ego_status``: the ego status in the planner (default), in the BEV only, or nowhere.

Li et al. (Is Ego Status All You Need, CVPR 2024): planner-side ego status lets a planner ignore
its cameras; official UniAD and VAD add the CAN bus to their BEV queries instead.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ma2t_pl.cli import main
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.models.layers import EGO_STATUS_OPTIONS, add_ego_status_to_bev, mlp
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch
from tests.models.model_checks import COARSE_GRID, check_losses_have_gradients
from tests.models.test_temporal import with_history

MODELS = ("uniad_mini", "vad_mini")
CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def build(name: str, seed: int = 0, history: int = 0, **kwargs) -> EndToEndModel:
    torch.manual_seed(seed)
    size = (COARSE_GRID.height // 2, COARSE_GRID.width // 2)
    model = build_model(
        name, grid=COARSE_GRID, dim=32, num_queries=16, bev_size=size, history=history, **kwargs
    )
    if history:  # as after some training: the history changes the outputs
        torch.nn.init.normal_(model.temporal_fusion.fuse[-1].weight, std=0.5)
    return model


def batches(history: int = 0) -> tuple[dict, dict]:
    """A batch and the same batch with another ego status (speed, accelerations, yaw rate)."""
    batch = make_batch(2, grid=COARSE_GRID, seed=2)
    if history:
        batch = with_history(batch, frames=history)
    other = dict(batch, ego_status=batch["ego_status"] + torch.tensor([4.0, 1.5, -0.5, 0.3]))
    return batch, other


def assert_same_result(a, b) -> None:
    for key, value in a.outputs.items():
        if torch.is_tensor(value):
            assert torch.equal(value, b.outputs[key]), key
    assert a.losses.keys() == b.losses.keys()
    for key, value in a.losses.items():
        assert torch.equal(value, b.losses[key]), key


@pytest.mark.parametrize("value", EGO_STATUS_OPTIONS)
@pytest.mark.parametrize("name", MODELS)
def test_every_value_gives_finite_outputs_and_losses_that_train(name: str, value: str) -> None:
    model = build(name, ego_status=value)
    out = model(make_batch(2, grid=COARSE_GRID)).outputs
    for key, tensor in out.items():
        if torch.is_tensor(tensor):
            assert torch.isfinite(tensor.float()).all(), key
    check_losses_have_gradients(model)
    if value == "bev":  # the BEV MLP is trained
        assert all(p.grad.abs().sum() > 0 for p in model.bev_ego_status_embed.parameters())


@pytest.mark.parametrize("name", MODELS)
def test_planner_reproduces_the_model_built_without_the_option(name: str) -> None:
    # the default is today's model: same initialisation for a seed, same state_dict keys, and a
    # state_dict loaded across (strictly) gives the same outputs, losses and gradients bit for bit
    old, new = build(name, seed=3), build(name, seed=3, ego_status="planner")
    old_state, new_state = old.state_dict(), new.state_dict()
    assert list(old_state) == list(new_state)
    assert all(torch.equal(old_state[k], new_state[k]) for k in old_state)
    loaded = build(name, seed=4, ego_status="planner")
    loaded.load_state_dict(old_state, strict=True)
    batch, _ = batches()
    a, b = old(batch), loaded(batch)
    assert_same_result(a, b)
    sum(a.losses.values()).backward()
    sum(b.losses.values()).backward()
    for (key, p), q in zip(old.named_parameters(), loaded.parameters(), strict=True):
        assert (p.grad is None) == (q.grad is None), key
        assert p.grad is None or torch.equal(p.grad, q.grad), key


@pytest.mark.parametrize("name", MODELS)
def test_each_value_holds_only_its_own_ego_status_parameters(name: str) -> None:
    keys = {value: list(build(name, ego_status=value).state_dict()) for value in EGO_STATUS_OPTIONS}
    assert any(k.startswith("ego_status_embed.") for k in keys["planner"])
    assert not any(k.startswith("bev_ego_status_embed.") for k in keys["planner"])
    assert any(k.startswith("bev_ego_status_embed.") for k in keys["bev"])
    assert not any(k.startswith("ego_status_embed.") for k in keys["bev"])
    assert not any("ego_status" in k for k in keys["none"])
    # a planner checkpoint loads into the other variants but for the ego-status MLPs
    bev = build(name, ego_status="bev")
    missing, unexpected = bev.load_state_dict(build(name).state_dict(), strict=False)
    assert missing and all(k.startswith("bev_ego_status_embed.") for k in missing)
    assert unexpected and all(k.startswith("ego_status_embed.") for k in unexpected)


@pytest.mark.parametrize("history", [0, 2])
@pytest.mark.parametrize("name", MODELS)
def test_without_planner_ego_status_nothing_reads_it_but_the_bev(name: str, history: int) -> None:
    batch, other = batches(history)
    with torch.no_grad():
        # "none": every output and loss is blind to the ego status
        none = build(name, history=history, ego_status="none")
        assert_same_result(none(batch), none(other))
        # "bev": the ego status changes the plan, through the BEV MLP alone
        bev = build(name, history=history, ego_status="bev")
        first, second = bev(batch), bev(other)
        assert not torch.allclose(first.outputs["plan_traj"], second.outputs["plan_traj"])
        assert not torch.allclose(first.outputs["map_seg"], second.outputs["map_seg"])
        last = bev.bev_ego_status_embed[-1]
        last.weight.zero_()
        last.bias.zero_()
        assert_same_result(bev(batch), bev(other))


@pytest.mark.parametrize("value", ["bev", "none"])
@pytest.mark.parametrize("name", MODELS)
def test_without_planner_ego_status_the_plan_is_the_heads_offsets_from_zero(
    name: str, value: str
) -> None:
    model = build(name, ego_status=value)
    with torch.no_grad():
        model.plan_head[-1].weight.zero_()
        model.plan_head[-1].bias.fill_(0.5)  # every step moves (0.5, 0.5)
        out = model(make_batch(2, grid=COARSE_GRID)).outputs
    steps = torch.arange(1.0, 7.0)[:, None].expand(6, 2) * 0.5
    torch.testing.assert_close(out["plan_traj"], steps.expand(2, 6, 2))


@pytest.mark.parametrize(("value", "moves"), [("planner", True), ("bev", False), ("none", False)])
def test_uniad_motion_extrapolates_the_ego_query_at_its_speed_only_with_planner(
    value: str, moves: bool
) -> None:
    model = build("uniad_mini", ego_status=value)
    seen = []
    model.motion.register_forward_pre_hook(lambda _, args: seen.append(args[3][:, -1]))
    batch = make_batch(2, grid=COARSE_GRID)
    with torch.no_grad():
        model(batch)
    speed = batch["ego_status"][:, 0]
    expected = torch.stack([torch.zeros(2), speed if moves else torch.zeros(2)], -1)
    assert torch.equal(seen[0], expected)  # the ego row of the velocities Motion gets


def test_the_bev_mlp_adds_one_vector_to_every_cell() -> None:
    torch.manual_seed(0)
    embed, bev, status = mlp(4, 8, 8), torch.randn(2, 8, 3, 5), torch.randn(2, 4)
    out = add_ego_status_to_bev(embed, bev, status)
    torch.testing.assert_close(out - bev, embed(status)[:, :, None, None].expand_as(bev))
    assert add_ego_status_to_bev(None, bev, status) is bev


@pytest.mark.parametrize("name", MODELS)
def test_an_unknown_value_names_the_option_and_the_choices(name: str) -> None:
    with pytest.raises(ValueError, match=r"ego_status must be one of 'planner', 'bev', 'none'"):
        build_model(name, ego_status="can_bus")


def test_the_cli_sets_the_option_and_refuses_an_unknown_value(capsys) -> None:
    config = f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}"
    with pytest.raises(SystemExit):
        main(["fit", config, "--model.model.init_args.ego_status=bev", "--print_config"])
    assert "ego_status: bev" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["fit", config, "--model.model.init_args.ego_status=can_bus", "--print_config"])
    assert "ego_status" in capsys.readouterr().err
