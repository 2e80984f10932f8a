"""Every metric under a 2-process gloo group equals its single-process value."""

import math
import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from datamodules import spec
from ma2t_pl.metrics import TASKS, task_metrics
from tests.metrics.builders import make_batch, make_outputs


def _dataset(n: int = 7) -> list[tuple[dict, dict]]:
    """Two scenes of noisy detections of a few moving agents, with every field every metric reads."""

    g = torch.Generator().manual_seed(0)
    hb, wb = spec.DEFAULT_BEV_GRID.shape
    agents = torch.rand(5, 2, generator=g) * 30 - 15
    items = []
    for k in range(n):
        scene, frame = divmod(k, 4)
        batch = make_batch(
            1,
            5,
            scene_index=torch.tensor([scene]),
            frame_index=torch.tensor([frame]),
            timestamp=torch.tensor([500_000 * frame]),
            gt_labels=torch.tensor([[0, 0, 5, 1, 0]]),
        )
        batch["agent_mask"][0, 4] = k % 2 == 0  # some samples pad an agent
        batch["gt_boxes"][0, :, :2] = agents + frame * torch.tensor([0.0, 1.0])
        steps = torch.arange(1.0, 13.0)[:, None] * torch.tensor([0.0, 1.0])
        batch["agent_fut_traj"][0] = batch["gt_boxes"][0, :, None, :2] + steps
        batch["agent_fut_mask"][0, :, 8:] = float(k % 3 != 0)
        batch["ego_fut_traj"][0, :, 1] = torch.arange(1.0, 7.0) * 2
        batch["ego_fut_mask"][0, 5] = float(k % 2)
        # scenario fields: abilities -1 / 0 / 1 and the three stop rules, a stop line 7 m ahead
        batch["ability"] = torch.tensor([k % 3 - 1])
        batch["stop_rule"] = torch.tensor([k % 3])
        batch["stop_line"] = torch.tensor([[[-3.0, 7.0], [3.0, 7.0]]])
        batch["map_masks"] = (torch.rand(1, 3, hb, wb, generator=g) > 0.7).float()
        batch["occ_future"] = (torch.rand(1, 5, hb, wb, generator=g) > 0.8).float()
        out = make_outputs(1, 6)
        out["det_boxes"][0, :5, :2] = batch["gt_boxes"][0, :, :2] + torch.randn(5, 2, generator=g)
        out["det_boxes"][0, :5, 8] = 2.0
        out["det_boxes"][0, 5, :2] = torch.tensor([25.0, 25.0])
        out["det_scores"] = torch.rand(1, 6, generator=g)
        out["det_labels"][0, :5] = batch["gt_labels"][0]
        out["motion_trajs"] = batch["agent_fut_traj"][0, torch.tensor([0, 1, 2, 3, 4, 0])][
            None, :, None
        ] + torch.randn(1, 6, 6, 12, 2, generator=g)
        out["map_seg"] = torch.randn(1, 3, hb, wb, generator=g)
        out["occ_logits"] = torch.randn(1, 5, hb, wb, generator=g)
        out["plan_traj"] = batch["ego_fut_traj"] + torch.randn(1, 6, 2, generator=g)
        items.append((out, batch))
    return items


def _values(items) -> dict[str, float]:
    metrics = task_metrics(TASKS, planning_convention="both")
    for out, batch in items:
        metrics.update(out, batch)
    return {k: float(v) for k, v in metrics.compute().items()}


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-5, abs_tol=1e-6)


def _worker(rank: int, port: int, expected: dict[str, float]) -> None:
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        got = _values(_dataset()[rank::2])  # rank 0: 4 samples, rank 1: 3 (uneven on purpose)
        wrong = {k: (got.get(k), v) for k, v in expected.items() if not _same(got.get(k, -1.0), v)}
        assert not wrong and set(got) == set(expected), f"rank {rank}: {wrong}"
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_values_equal_single_process():
    expected = _values(_dataset())
    assert 0 < expected["det_map"] < 1 and 0 < expected["track_amota"] <= 1  # a non-trivial case
    assert expected["motion_matched"] > 0
    assert {"plan_l2_at_avg/free", "plan_col_upto_avg/overtaking"} <= set(expected)
    assert "plan_rule_violation/stop_sign" in expected and "plan_l2_at_avg/give_way" not in expected
    mp.spawn(_worker, args=(_free_port(), expected), nprocs=2, join=True)
