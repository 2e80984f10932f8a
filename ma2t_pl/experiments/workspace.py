"""The output folder of a preset's experiments: where runs, evaluations and data go, and how
the steps get their data and model sections.

The preset's generated dataroot is made once under the folder (on a temporary name, then
renamed, so ranks that race leave one); result files are written by rank 0 only, atomically.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.checkpoints import class_path
from ma2t_pl.experiments.presets import Preset
from ma2t_pl.models.registry import model_class


@dataclass
class Workspace:
    """The output folder of a preset's experiments and how to run their steps."""

    root: Path
    preset: Preset
    accelerator: str = "auto"
    devices: int | str = 1
    num_nodes: int = 1
    progress: bool = True

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def evals(self) -> Path:
        return self.root / "eval"

    def checkpoint(self, ref: str) -> Path:
        """``job`` -> its ``last.ckpt``; ``job@epoch-02`` -> that epoch's checkpoint."""
        job, _, tag = ref.partition("@")
        return self.runs / job / "checkpoints" / f"{tag or 'last'}.ckpt"

    def data_root(self) -> str | None:
        """The dataroot of the preset: generated once under the workspace, or the default."""
        spec = self.preset.generated
        if spec is None:
            return None
        root = self.root / "data" / "nuscenes"
        if not root.exists():
            from datamodules.synthetic.generate import generate_dataroot

            tmp = root.with_name(f".nuscenes.tmp-{os.getpid()}")
            shutil.rmtree(tmp, ignore_errors=True)
            generate_dataroot(
                tmp,
                scenes=spec.scenes,
                seed=spec.seed,
                image_size=spec.image_size,
                version=spec.version,
                workers=1,
                samples_per_scene=spec.samples_per_scene,
            )
            try:
                os.rename(tmp, root)
            except OSError:  # another rank was first
                shutil.rmtree(tmp, ignore_errors=True)
        return str(root)

    def data_section(self) -> dict[str, Any]:
        cache = str(self.root / "cache") if self.preset.generated else None
        return self.preset.data_section(self.data_root(), cache)

    def datamodule(self) -> Any:
        from datamodules.datamodule import NuScenesDataModule

        return NuScenesDataModule(**self.data_section())

    def model_section(self, model: str) -> tuple[str, dict[str, Any]]:
        """(class path, init args) of a registered model, with the preset's arguments."""
        cls = model_class(model)
        return class_path(cls), dict(self.preset.model_args.get(model, {}))


def write_json(path: Path, data: Any) -> None:
    """Rank 0 writes ``data`` to ``path`` via a temporary file, so a reader never sees half."""
    if rank_zero_only.rank != 0:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)
