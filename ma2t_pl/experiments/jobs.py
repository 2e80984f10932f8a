"""The steps an experiment is made of: train, evaluate, transfer.

Every step writes its result file last and atomically (``done.json`` of a training run,
``results.json`` of an evaluation), so "the file exists" means "the step finished": a rerun of
the experiment skips it (:mod:`~ma2t_pl.experiments.scheduler` runs each step once). A training
run killed half way resumes from its ``last.ckpt``.

Training goes through the project's own ``ma2t fit``: the step writes a complete LightningCLI
config (the method's shipped file, ``ma2t_pl/configs/``, with the preset's data, schedule and
paths filled in) to ``<out>/configs/<job>.yaml`` and runs ``ma2t fit --config`` on it, so any run
of an experiment can be repeated or moved to a cluster on its own with that one file. Under DDP
(e.g. ``srun`` with several tasks) every rank runs every step; only rank 0 writes result files.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.checkpoints import load_model
from ma2t_pl.config_files import config_file
from ma2t_pl.evaluation.report import write_tables
from ma2t_pl.evaluation.runner import evaluate, transfer_attacks
from ma2t_pl.evaluation.specs import AttackSettings, parse_attacks
from ma2t_pl.evaluation.trainer import EvaluationRun
from ma2t_pl.experiments.presets import Preset, Schedule
from ma2t_pl.experiments.workspace import Workspace, write_json
from ma2t_pl.lightning_cli import lightning_main

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

METHODS: tuple[str, ...] = ("vanilla", "ma2t", "fat", "p1", "p2", "pinf")


# ---------------------------------------------------------------------------------- training
@dataclass
class TrainJob:
    """One ``ma2t fit``: a method's config for one model and seed, with ablation edits.

    ``points`` replaces the adversary's budgets (``{point: {norm, eps, ...}}``), ``objective``
    its objective, ``dwaa`` updates the DWAA callback's arguments, ``freeze`` lists module
    prefixes not to train, ``every_epoch`` keeps a checkpoint per epoch (``job@epoch-NN``),
    ``optimizer`` overrides ``lr``/``weight_decay``/``warmup_steps`` of the model section.
    """

    name: str
    method: str
    model: str
    seed: int
    schedule: Schedule
    init_from: str | None = None
    points: Mapping[str, Mapping[str, Any]] | None = None
    objective: str | None = None
    dwaa: Mapping[str, Any] = field(default_factory=dict)
    freeze: Sequence[str] = ()
    every_epoch: bool = False
    optimizer: Mapping[str, Any] = field(default_factory=dict)

    @property
    def base_config(self) -> Traversable:
        """The method's shipped config for the model (:mod:`ma2t_pl.config_files`)."""
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; known: {', '.join(METHODS)}")
        return config_file(f"{self.method}_{self.model}")

    def done_file(self, ws: Workspace) -> Path:
        return ws.runs / self.name / "done.json"

    def needs(self) -> set[str]:
        """The jobs whose checkpoints this one reads."""
        return {job_of(self.init_from)} if self.init_from is not None else set()

    def config(self, ws: Workspace) -> dict[str, Any]:
        """The complete LightningCLI config of this run."""
        cfg = copy.deepcopy(yaml.safe_load(self.base_config.read_text()))
        cfg["seed_everything"] = self.seed
        trainer = cfg["trainer"]
        trainer.update(
            accelerator=ws.accelerator,
            devices=ws.devices,
            num_nodes=ws.num_nodes,
            max_epochs=self.schedule.epochs,
            limit_train_batches=self.schedule.train_batches,
            limit_val_batches=ws.preset.train_val_batches,
            enable_progress_bar=ws.progress,
        )
        trainer["logger"]["init_args"].update(save_dir=str(ws.runs), name=self.name, version="tb")
        callbacks = trainer["callbacks"]
        for cb in callbacks:
            args = cb.setdefault("init_args", {})
            if cb["class_path"].endswith("ModelCheckpoint"):
                args["dirpath"] = str(ws.runs / self.name / "checkpoints")
                if self.every_epoch and args.get("filename") != "last":
                    args.update(
                        filename="epoch-{epoch:02d}",
                        auto_insert_metric_name=False,
                        save_top_k=-1,
                        every_n_epochs=1,
                    )
            if cb["class_path"].endswith("DWAA"):
                args["interval"] = ws.preset.dwaa_interval
                args.update(self.dwaa)
        if self.dwaa and not any(cb["class_path"].endswith("DWAA") for cb in callbacks):
            raise ValueError(f"job {self.name}: {self.base_config.name} has no DWAA callback")
        model = cfg["model"]
        class_path, init_args = ws.model_section(self.model)
        model["model"] = {"class_path": class_path, "init_args": init_args}
        model["init_checkpoint"] = (
            str(ws.checkpoint(self.init_from)) if self.init_from is not None else None
        )
        if self.freeze:
            model["freeze"] = list(self.freeze)
        model.update(self.optimizer)
        adversary = model.get("adversary")
        if (self.points is not None or self.objective is not None) and adversary is None:
            raise ValueError(f"job {self.name}: {self.base_config.name} trains without noise")
        if self.points is not None:
            adversary["points"] = {k: dict(v) for k, v in self.points.items()}
        if self.objective is not None:
            adversary["objective"] = self.objective
        cfg["data"] = ws.data_section()
        return cfg

    def run(self, ws: Workspace) -> dict[str, Any]:
        config_path = ws.root / "configs" / f"{self.name}.yaml"
        config_path.parent.mkdir(parents=True, exist_ok=True)
        if rank_zero_only.rank == 0:
            config_path.write_text(yaml.safe_dump(self.config(ws), sort_keys=False))
        else:  # every rank needs the file; wait for rank 0's
            while not config_path.exists():
                time.sleep(0.5)
        args = ["fit", "--config", str(config_path)]
        last = ws.checkpoint(self.name)
        resumed = last.exists()
        if resumed:
            args += ["--ckpt_path", str(last)]  # an interrupted run continues
        start = time.perf_counter()
        cli = lightning_main(args)
        record = {
            "job": self.name,
            "config": str(config_path),
            "wall_s": round(time.perf_counter() - start, 1),
            "resumed": resumed,
            "global_step": int(cli.trainer.global_step),
            "skipped_steps": int(getattr(cli.model, "skipped_steps", 0)),
            "val": {k: float(v) for k, v in cli.trainer.callback_metrics.items()},
            "loss_weights": dict(getattr(cli.model, "loss_weights", {})),
        }
        write_json(self.done_file(ws), record)
        return record


# -------------------------------------------------------------------------------- evaluation
@dataclass
class EvalJob:
    """``ma2t evaluate`` of some checkpoints of one architecture, as one results.json."""

    name: str
    model: str
    checkpoints: Mapping[str, str]
    attacks: str = "clean"
    adaptive: str = ""
    corruptions: str = ""
    sanity: bool = False
    figure: bool = False
    seed: int = 0

    def done_file(self, ws: Workspace) -> Path:
        return ws.evals / self.name / "results.json"

    def needs(self) -> set[str]:
        return {job_of(ref) for ref in self.checkpoints.values()}

    def run(self, ws: Workspace) -> dict[str, Any]:
        out = ws.evals / self.name
        out.mkdir(parents=True, exist_ok=True)
        class_path, init_args = ws.model_section(self.model)
        start = time.perf_counter()
        results = evaluate(
            {label: ws.checkpoint(ref) for label, ref in self.checkpoints.items()},
            ws.datamodule(),
            parse_attacks(self.attacks, self.adaptive, self.corruptions),
            attack_settings(ws.preset, self.seed),
            evaluation_run(ws),
            class_path=class_path,
            init_args=init_args,
            sanity=self.sanity,
            work_dir=out,
            figure=out / "sample.png" if self.figure else None,
        )
        results["wall_s"] = round(time.perf_counter() - start, 1)
        if rank_zero_only.rank == 0:
            write_tables(results, out)
        write_json(self.done_file(ws), results)
        return results


@dataclass
class TransferJob:
    """Black-box transfer (Table II): perturbations made on ``sources``, judged on ``targets``.

    ``sources`` maps a row label to ``(architecture, checkpoint ref)``; the image attacks of
    ``attacks`` are run on each source, stored, and applied to every target; each cell keeps
    the strongest of them, as the paper reports. The results document has the layout of
    ``ma2t evaluate --transfer-from`` (``models.<target>.transfer.<source>``).
    """

    name: str
    model: str
    targets: Mapping[str, str]
    sources: Mapping[str, tuple[str, str]]
    attacks: str
    seed: int = 0

    def done_file(self, ws: Workspace) -> Path:
        return ws.evals / self.name / "results.json"

    def needs(self) -> set[str]:
        refs = [*self.targets.values(), *(ref for _, ref in self.sources.values())]
        return {job_of(ref) for ref in refs}

    def run(self, ws: Workspace) -> dict[str, Any]:
        out = ws.evals / self.name
        specs = [s for s in parse_attacks(self.attacks) if s.kind == "image"]
        if not specs:
            raise ValueError(f"transfer job {self.name}: needs image attacks, got {self.attacks}")
        settings, run, dm = (
            attack_settings(ws.preset, self.seed),
            evaluation_run(ws),
            ws.datamodule(),
        )
        start = time.perf_counter()
        results: dict[str, Any] = {
            "settings": {
                "attacks": [s.label for s in specs],
                "seed": self.seed,
                **settings.describe(),
            },
            "models": {},
            "sources": {},
            "sanity": None,
        }
        targets = {
            label: load_model(ws.checkpoint(ref), *ws.model_section(self.model))
            for label, ref in self.targets.items()
        }
        for label, ref in self.targets.items():
            results["models"][label] = {
                "checkpoint": str(ws.checkpoint(ref)),
                "attacks": {},
                "transfer": {},
            }
        for source, (arch, ref) in self.sources.items():
            model = load_model(ws.checkpoint(ref), *ws.model_section(arch))
            own, transferred = transfer_attacks(
                model, targets, dm, specs, settings, run, out / "store" / source
            )
            results["sources"][source] = {
                "checkpoint": str(ws.checkpoint(ref)),
                "architecture": arch,
                "attacks": own,
            }
            for label, entry in transferred.items():
                results["models"][label]["transfer"][source] = entry
        results["wall_s"] = round(time.perf_counter() - start, 1)
        if rank_zero_only.rank == 0:
            write_tables(results, out)
        write_json(self.done_file(ws), results)
        return results


def attack_settings(preset: Preset, seed: int) -> AttackSettings:
    return AttackSettings(
        steps=preset.attack_steps,
        restarts=preset.attack_restarts,
        square_queries=preset.square_queries,
        objective="total",
        seed=seed,
        apgd_steps=preset.attack_steps,  # a preset that shortens attacks shortens APGD too
    )


def evaluation_run(ws: Workspace) -> EvaluationRun:
    return EvaluationRun(
        limit_batches=ws.preset.eval_batches,
        accelerator=ws.accelerator,
        devices=ws.devices,
        progress=ws.progress,
        trainer_kwargs={"num_nodes": ws.num_nodes} if ws.num_nodes > 1 else {},
    )


Job = TrainJob | EvalJob | TransferJob


def job_of(ref: str) -> str:
    """``job@epoch-02`` -> ``job``: the job whose run writes that checkpoint."""
    return ref.partition("@")[0]
