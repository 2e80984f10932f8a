"""The tiny ``ma2t fit`` the training tests run: its override YAML and its command-line arguments.

A stock config (``configs/<mode>_uniad_mini.yaml``) is shrunk to a UniAD-mini of width 8 on
the session's small dataroot, with no logger, no progress bar and no validation, so that a fit
of a few optimizer steps takes seconds; each test adds its own callbacks and trainer settings.
"""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TINY_UNIAD = "{dim: 8, bev_size: [8, 8], num_queries: 8, num_map_queries: 4, modes: 2}"


def config(mode: str) -> Path:
    """The stock UniAD-mini config of ``mode`` (``ma2t``, ``vanilla``, ``pinf``, ...)."""
    return REPO / "configs" / f"{mode}_uniad_mini.yaml"


def overrides(callbacks: str, trainer: str = "") -> str:
    """The second config: a quiet tiny fit with the YAML list items ``callbacks`` (each
    ``    - class_path: ...``); ``trainer`` holds further trainer lines (``  key: value``)."""
    return f"""
trainer:
  logger: false
  enable_progress_bar: false
  enable_model_summary: false
  limit_val_batches: 0
{trainer}  callbacks:
{callbacks}model:
  init_checkpoint: null
  warmup_steps: 1
  model:
    class_path: ma2t_pl.models.UniADMini
    init_args: {TINY_UNIAD}
"""


def fit_args(
    mode: str,
    root: Path,
    run: Path,
    max_steps: int,
    *,
    batch_size: int = 1,
    num_workers: int = 0,
    cache: Path | None = None,
) -> list[str]:
    """``ma2t fit`` arguments for the stock ``mode`` config and ``run / 'overrides.yaml'`` on
    the dataroot ``root`` (1 val scene): ``max_steps`` optimizer steps, one attack step per
    batch, the sample cache in ``cache`` (default: beside ``run``)."""
    adversary = [] if mode == "vanilla" else ["--model.adversary.steps=1"]
    return [
        "fit", f"--config={config(mode)}", f"--config={run / 'overrides.yaml'}", *adversary,
        f"--data.dataroot={root}", "--data.version=v1.0-mini", "--data.val_scenes=1",
        f"--data.batch_size={batch_size}", f"--data.num_workers={num_workers}",
        f"--data.cache_dir={cache or run.parent / 'cache'}", f"--trainer.max_steps={max_steps}",
        "--trainer.max_epochs=-1", f"--trainer.default_root_dir={run}",
    ]  # fmt: skip
