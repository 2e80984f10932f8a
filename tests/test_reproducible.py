"""The same ``ma2t fit`` command and seed train the same weights, bit for bit (on CPU).

MA2T (PGD with a random start, DWAA) on a tiny UniAD-mini, with two loader worker processes, run
twice in one process after other work has moved every global random stream: parameters,
optimizer state and DWAA state must be equal; a third run with another seed must differ (the
seed is what fixes them). ``ma2t fit`` runs with deterministic algorithms where torch has them
(``trainer.deterministic: warn``, the CLI's default), and every loader worker is seeded from
the run's seed, its rank and its number (``datamodules.loaders.seed_worker``).
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from callbacks.dwaa import DWAA
from ma2t_pl.cli import main

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ma2t_uniad_mini.yaml"
OVERRIDES = """
trainer:
  logger: false
  enable_progress_bar: false
  enable_model_summary: false
  limit_val_batches: 0
  callbacks:
    - class_path: callbacks.DWAA
      init_args: {interval: 1}
model:
  init_checkpoint: null
  warmup_steps: 1
  model:
    class_path: ma2t_pl.models.UniADMini
    init_args: {dim: 8, bev_size: [8, 8], num_queries: 8, num_map_queries: 4, modes: 2}
"""


def fit(root: Path, run: Path, seed: int) -> dict[str, Any]:
    run.mkdir()
    (run / "overrides.yaml").write_text(OVERRIDES)
    torch.manual_seed(1234 + seed)  # stir every global stream: the run must not depend on them
    np.random.seed(99)
    random.seed(7)
    old = Path.cwd()
    os.chdir(run)
    try:
        cli = main(
            [
                "fit", f"--config={CONFIG}", f"--config={run / 'overrides.yaml'}",
                f"--seed_everything={seed}", "--model.adversary.steps=1",
                f"--data.dataroot={root}", "--data.version=v1.0-mini", "--data.val_scenes=1",
                "--data.batch_size=2", "--data.num_workers=2",
                f"--data.cache_dir={run.parent / 'cache'}", "--trainer.max_steps=3",
                "--trainer.max_epochs=-1", f"--trainer.default_root_dir={run}",
            ]
        )  # fmt: skip
    finally:
        os.chdir(old)
    assert torch.are_deterministic_algorithms_enabled()
    return {
        "weights": {k: v.clone() for k, v in cli.model.model.state_dict().items()},
        "optimizer": cli.trainer.optimizers[0].state_dict(),
        "dwaa": next(c for c in cli.trainer.callbacks if isinstance(c, DWAA)).state_dict(),
        "step": cli.trainer.global_step,
    }


@pytest.fixture(scope="module")
def runs(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    base = tmp_path_factory.mktemp("reproducible")
    return [fit(small_dataroot, base / name, seed) for name, seed in (("a", 0), ("b", 0), ("c", 1))]


def test_the_same_command_and_seed_train_identical_weights(runs):
    a, b, _ = runs
    assert a["step"] == b["step"] == 3
    differ = [k for k in a["weights"] if not torch.equal(a["weights"][k], b["weights"][k])]
    assert not differ, f"weights differ between two identical runs: {differ[:5]}"
    for key, state in a["optimizer"]["state"].items():
        for name, value in state.items():
            assert torch.equal(
                torch.as_tensor(value), torch.as_tensor(b["optimizer"]["state"][key][name])
            )
    assert a["dwaa"] == b["dwaa"] and a["dwaa"]["updates"] > 0


def test_another_seed_trains_other_weights(runs):
    a, _, c = runs
    assert any(not torch.equal(a["weights"][k], c["weights"][k]) for k in a["weights"])
