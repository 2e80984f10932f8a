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
from tests import tiny_fit

OVERRIDES = tiny_fit.overrides("    - class_path: callbacks.DWAA\n      init_args: {interval: 1}\n")


def fit(root: Path, run: Path, seed: int) -> dict[str, Any]:
    run.mkdir()
    (run / "overrides.yaml").write_text(OVERRIDES)
    torch.manual_seed(1234 + seed)  # stir every global stream: the run must not depend on them
    np.random.seed(99)
    random.seed(7)
    old = Path.cwd()
    os.chdir(run)
    try:
        args = tiny_fit.fit_args("ma2t", root, run, 3, batch_size=2, num_workers=2)
        cli = main([*args, f"--seed_everything={seed}"])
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
