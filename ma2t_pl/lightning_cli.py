"""``ma2t fit|validate|test|predict``: the LightningCLI over DrivingModule and NuScenesDataModule.

One entry point, :func:`lightning_main`, for the ``ma2t`` command (:mod:`ma2t_pl.cli`) and for
the experiments' training steps (:mod:`ma2t_pl.experiments.jobs`), which run ``fit`` on the
config they write.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lightning.pytorch.cli import LightningCLI

from datamodules.datamodule import NuScenesDataModule
from ma2t_pl.checkpoints import load_checkpoint
from ma2t_pl.lightning_module import DrivingModule

CKPT_NAMES = ("last", "best", "hpc")  # --ckpt_path values Lightning resolves itself


class MA2TCLI(LightningCLI):
    """LightningCLI whose checkpoints are always read with ``weights_only=True``."""

    def parse_arguments(self, parser: Any, args: Any) -> None:
        # lightning_main() always passes the argument list, the console script's included, so
        # Lightning's warning about args beside sys.argv would print on every command.
        self.config = parser.parse_args(args)

    def _parse_ckpt_path(self) -> None:
        # Lightning reads --ckpt_path here for its hyperparameters; a truncated or foreign
        # file would end in a deserialiser's traceback, so the failure is diagnosed again by
        # the project's reader, whose error names the file (the file is read once if sound)
        try:
            super()._parse_ckpt_path()
        except Exception:
            ckpt = self.config[self.config.subcommand].get("ckpt_path")
            if isinstance(ckpt, str) and Path(ckpt).is_file():
                load_checkpoint(Path(ckpt))
            raise

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if "weights_only" in kwargs and kwargs["weights_only"] is None:
            kwargs["weights_only"] = True
        ckpt = kwargs.get("ckpt_path")
        if (
            isinstance(ckpt, str)
            and ckpt not in CKPT_NAMES
            and not ckpt.startswith("registry")
            and "://" not in ckpt
            and not Path(ckpt).is_file()
        ):
            raise FileNotFoundError(f"--ckpt_path {ckpt}: no such checkpoint file")
        return kwargs


def lightning_main(args: list[str]) -> LightningCLI:
    """Run ``fit``/``validate``/``test``/``predict`` with ``args``; returns the CLI object."""
    return MA2TCLI(
        DrivingModule,
        NuScenesDataModule,
        args=args,
        save_config_kwargs={"overwrite": True},
        # deterministic algorithms where torch has them (warn where it has none): with the seed,
        # the same command trains the same weights (tests/test_reproducible.py)
        trainer_defaults={"inference_mode": False, "deterministic": "warn"},
    )
