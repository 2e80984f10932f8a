"""Checks both mini models share: contract shapes, losses, gradients, determinism, overfitting."""

from __future__ import annotations

import torch

from datamodules.spec import DEFAULT_BEV_GRID, DETECTION_CLASSES, MAP_CLASSES, BEVGrid
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch

TARGET_KEYS = (
    "gt_boxes",
    "gt_labels",
    "gt_instance",
    "agent_mask",
    "agent_fut_traj",
    "agent_fut_yaw",
    "agent_fut_mask",
    "map_masks",
    "map_vectors",
    "map_vector_labels",
    "occ_future",
    "ego_fut_traj",
    "ego_fut_mask",
)


# A coarse grid (32 x 32 cells of 2 m, BEV features 16 x 16) for the tests that run many passes.
COARSE_GRID = BEVGrid(resolution=2.0)


def small_model(name: str, seed: int = 0, grid: BEVGrid = DEFAULT_BEV_GRID) -> EndToEndModel:
    torch.manual_seed(seed)
    size = (grid.height // 2, grid.width // 2)  # BEV features at half the target resolution
    return build_model(name, grid=grid, dim=32, num_queries=16, bev_size=size)


def small_model_without_plan_residual(name: str) -> EndToEndModel:
    """``small_model(name)`` whose planning head outputs zero: its plans are the prior alone."""
    model = small_model(name)
    with torch.no_grad():
        model.plan_head[-1].weight.zero_()
        model.plan_head[-1].bias.zero_()
    return model


def check_common_outputs(out: dict, batch_size: int, queries: int) -> None:
    b, q = batch_size, queries
    expected = {
        "det_boxes": ((b, q, 9), torch.float32),
        "det_scores": ((b, q), torch.float32),
        "det_labels": ((b, q), torch.int64),
        "map_seg": ((b, len(MAP_CLASSES), 64, 64), torch.float32),
        "motion_trajs": ((b, q, 6, 12, 2), torch.float32),
        "motion_scores": ((b, q, 6), torch.float32),
        "plan_traj": ((b, 6, 2), torch.float32),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(out[key].shape) == shape, key
        assert out[key].dtype == dtype, key
        assert torch.isfinite(out[key].float()).all(), key
    assert ((out["det_scores"] >= 0) & (out["det_scores"] <= 1)).all()
    assert ((out["det_labels"] >= 0) & (out["det_labels"] < len(DETECTION_CLASSES))).all()
    assert (out["det_boxes"][..., 3:6] > 0).all()


def check_losses_have_gradients(model: EndToEndModel) -> None:
    """Every module loss is a finite scalar and reaches the parameters of its own stage."""

    out = model(make_batch(2, grid=model.grid))
    assert tuple(out.losses) == model.module_names
    for name, loss in out.losses.items():
        assert loss.dim() == 0 and torch.isfinite(loss), name
        grads = torch.autograd.grad(
            loss, list(model.parameters()), allow_unused=True, retain_graph=True
        )
        assert all(g is None or torch.isfinite(g).all() for g in grads), name
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    sum(out.losses.values()).backward()
    for pname, p in model.backbone.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


def check_eval_without_targets(model: EndToEndModel) -> dict:
    batch = {k: v for k, v in make_batch(2).items() if k not in TARGET_KEYS}
    model.eval()
    with torch.no_grad():
        out = model(batch)
    model.train()
    assert out.losses == {}
    return out.outputs


def check_deterministic(name: str) -> None:
    batch = make_batch(2, grid=COARSE_GRID, seed=3)
    a = small_model(name, seed=7, grid=COARSE_GRID)(batch)
    b = small_model(name, seed=7, grid=COARSE_GRID)(batch)
    for key, value in a.outputs.items():
        assert torch.equal(value, b.outputs[key]), key
    for key, value in a.losses.items():
        assert torch.equal(value, b.losses[key]), key
    other = small_model(name, seed=8, grid=COARSE_GRID)(batch)
    assert not torch.equal(a.outputs["plan_traj"], other.outputs["plan_traj"])


def check_overfits_one_batch(name: str, steps: int = 30) -> None:
    """Every module loss ends well below where it started on a single repeated batch."""

    model = small_model(name, grid=COARSE_GRID)
    batch = make_batch(1, grid=COARSE_GRID, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(steps):
        losses = model(batch).losses
        history.append({k: v.item() for k, v in losses.items()})
        opt.zero_grad()
        sum(losses.values()).backward()
        opt.step()
    # The best of the last twelfth of the steps: which queries the heatmap peaks seed, and so
    # which get matched, changes from step to step, and the motion loss jumps with it.
    window = max(3, steps // 12)
    for key in model.module_names:
        first, last = history[0][key], min(h[key] for h in history[-window:])
        assert last < 0.8 * first, f"{name} {key}: {first:.3f} -> {last:.3f}"
