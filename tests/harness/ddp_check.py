"""Check that every training mode keeps its ranks in step under 2-process CPU (gloo) DDP.

For each mode (``ma2t``: module-wise noise + DWAA, ``pinf``: an image-only baseline,
``vanilla``: clean, ``warm_start``: MA2T with the warm-start schedule, whose per-sample noise
store must also be the same on both ranks, ``free``: MA2T with free training, 2 replays) it runs ``ma2t fit`` on the mode's UniAD-mini config, shrunk to a tiny model
and ``--steps`` optimizer steps (one per epoch: 4 train samples, batch 2 per rank), with ``--trainer.strategy=ddp --trainer.devices=2``. At the end
of training :class:`CrossRankCheck` gathers, on every rank, the model parameters, the DWAA state
and the LightningModule's ``loss_weights`` of both ranks and fails the run unless they are
identical; it also checks that in each epoch the ranks trained on disjoint samples (else
equality proves nothing) and that the parameters moved. Each rank writes ``<workdir>/<mode>_rank<r>.json``.

Run it as a script (Lightning's ``ddp`` relaunches ``sys.argv``, so every rank runs the same
sequence of fits)::

    python tests/harness/ddp_check.py --dataroot DATAROOT --workdir DIR [--modes ma2t pinf vanilla]

Exit status 0 means every mode passed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
import torch.distributed as dist

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO), str(Path(__file__).resolve().parent)]

from callbacks.dwaa import DWAA  # noqa: E402
from ma2t_pl.cli import main  # noqa: E402
from tests import tiny_fit  # noqa: E402

MODES = ("ma2t", "pinf", "vanilla", "warm_start", "free")
CONFIG = {"warm_start": "ma2t", "free": "ma2t"}  # the modes that are a stock config with options
EXTRA = {
    "warm_start": ["--model.adversary.schedule=warm_start"],
    "free": ["--model.adversary.schedule=free", "--model.adversary.replays=2"],
}


def overrides(mode: str, workdir: Path, interval: int) -> str:
    """Second config: no logger or validation, a tiny model, DWAA (ma2t) and the rank check."""
    dwaa = (
        f"    - class_path: callbacks.DWAA\n      init_args: {{interval: {interval}}}\n"
        if mode in ("ma2t", "warm_start", "free")
        else ""
    )
    return tiny_fit.overrides(
        "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
        f"      init_args: {{dirpath: {workdir / mode / 'checkpoints'}, monitor: null, "
        "save_top_k: 0}\n"
        f"{dwaa}    - class_path: ddp_check.CrossRankCheck\n"
        f"      init_args: {{out: {workdir / mode}}}\n"
    )


class CrossRankCheck(pl.Callback):
    """Fails the fit unless all ranks end with the same parameters and DWAA state."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)
        self.tokens: list[str] = []
        self.start: torch.Tensor | None = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.start = _flat_params(pl_module)

    def on_train_batch_start(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        self.tokens.extend(f"{trainer.current_epoch}/{t}" for t in batch["sample_token"])

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not dist.is_initialized() or dist.get_world_size() != 2:
            raise RuntimeError("ddp_check: expected a 2-process process group")
        dwaa = [c for c in trainer.callbacks if isinstance(c, DWAA)]
        store = pl_module.warm_start
        mine = {
            "params": _flat_params(pl_module),
            "warm_start": None if store is None else store.state_dict()["entries"],
            "dwaa": dwaa[0].state_dict() if dwaa else None,
            "loss_weights": dict(pl_module.loss_weights),
            "global_step": trainer.global_step,
            "tokens": sorted(self.tokens),
        }
        gathered: list[Any] = [None, None]
        dist.all_gather_object(gathered, mine)
        a, b = gathered
        report = {
            "rank": trainer.global_rank,
            "world_size": trainer.world_size,
            "global_step": trainer.global_step,
            "params_equal": bool(torch.equal(a["params"], b["params"])),
            "params_moved": bool(not torch.equal(self.start, mine["params"])),
            "dwaa_equal": a["dwaa"] == b["dwaa"],
            "loss_weights_equal": a["loss_weights"] == b["loss_weights"],
            "warm_start_equal": _same_entries(a["warm_start"], b["warm_start"]),
            "warm_start_samples": None if store is None else len(store),
            "dwaa_updates": mine["dwaa"]["updates"] if mine["dwaa"] else None,
            "loss_weights": mine["loss_weights"],
            "steps_equal": a["global_step"] == b["global_step"],
            "disjoint_samples": not set(a["tokens"]) & set(b["tokens"]),
            "samples": len(mine["tokens"]),
        }
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out.parent / f"{self.out.name}_rank{trainer.global_rank}.json"
        path.write_text(json.dumps(report, indent=1))
        failed = [k for k, v in report.items() if v is False]
        if failed:
            raise RuntimeError(f"ddp_check rank {trainer.global_rank}: {failed} ({report})")


def _same_entries(a: dict | None, b: dict | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.keys() == b.keys() and all(
        a[s].keys() == b[s].keys() and all(torch.equal(a[s][k], b[s][k]) for k in a[s]) for s in a
    )


def _flat_params(pl_module: pl.LightningModule) -> torch.Tensor:
    return torch.cat([p.detach().flatten().cpu() for p in pl_module.parameters()])


def fit(mode: str, args: argparse.Namespace) -> None:
    workdir = args.workdir.resolve()
    config = workdir / f"{mode}_overrides.yaml"
    # Every rank writes the same text; the rename keeps a reader from seeing half a file.
    workdir.mkdir(parents=True, exist_ok=True)
    tmp = config.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(overrides(mode, workdir, args.interval))
    tmp.replace(config)
    adversary = [] if mode == "vanilla" else [f"--model.adversary.steps={args.pgd_steps}"]
    adversary += EXTRA.get(mode, [])
    main(
        [
            "fit",
            f"--config={REPO / 'configs' / f'{CONFIG.get(mode, mode)}_uniad_mini.yaml'}",
            f"--config={config}",
            *adversary,
            f"--data.dataroot={args.dataroot}",
            "--data.version=v1.0-mini",
            "--data.val_scenes=1",
            "--data.batch_size=2",
            "--data.num_workers=0",
            f"--data.cache_dir={workdir / 'cache'}",
            f"--trainer.max_steps={args.steps}",
            f"--trainer.default_root_dir={workdir / mode}",
            "--trainer.accelerator=cpu",
            "--trainer.strategy=ddp",
            "--trainer.devices=2",
            "--trainer.max_epochs=-1",
        ]
    )


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataroot", type=Path, required=True, help="a v1.0-mini dataroot")
    parser.add_argument("--workdir", type=Path, required=True, help="folder for outputs")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--steps", type=int, default=6, help="optimizer steps per mode")
    parser.add_argument("--interval", type=int, default=2, help="DWAA interval (ma2t)")
    parser.add_argument("--pgd-steps", type=int, default=1, help="attack steps per batch")
    return parser.parse_args(argv)


if __name__ == "__main__":
    arguments = parse(sys.argv[1:])
    try:
        for name in arguments.modes:
            fit(name, arguments)
    finally:
        # gloo's threads may abort the process at interpreter exit otherwise (exit -6)
        if dist.is_initialized():
            dist.destroy_process_group()
