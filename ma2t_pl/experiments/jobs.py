"""The steps an experiment is made of (train, evaluate, transfer) and how each runs exactly once.

Every step writes its result file last and atomically (``done.json`` of a training run,
``results.json`` of an evaluation), so "the file exists" means "the step finished": a rerun of
the experiment skips it. A training run killed half way resumes from its ``last.ckpt``.

Training goes through the project's own ``ma2t fit``: the step writes a complete LightningCLI
config (the method's shipped file, ``ma2t_pl/configs/``, with the preset's data, schedule and paths filled
in) to ``<out>/configs/<job>.yaml`` and runs ``ma2t fit --config`` on it, so any run of an
experiment can be repeated or moved to a cluster on its own with that one file. Under DDP (e.g.
``srun`` with several tasks) every rank runs every step; only rank 0 writes result files, and
which steps to skip is decided once, before any runs, so all ranks agree. Single processes
claim each step right before running it (``running.lock``), so several experiment commands
can share one output folder and its common steps.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.checkpoints import class_path, load_model
from ma2t_pl.config_files import config_file
from ma2t_pl.evaluation.report import write_tables
from ma2t_pl.evaluation.runner import evaluate, transfer_attacks
from ma2t_pl.evaluation.specs import AttackSettings, parse_attacks
from ma2t_pl.evaluation.trainer import EvaluationRun
from ma2t_pl.experiments.presets import Preset, Schedule
from ma2t_pl.lightning_cli import lightning_main
from ma2t_pl.models.registry import model_class

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

METHODS: tuple[str, ...] = ("vanilla", "ma2t", "fat", "p1", "p2", "pinf")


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


def unique_jobs(jobs: Sequence[Job]) -> dict[str, Job]:
    """The jobs by name, in first-seen order; one name must always mean the same job."""
    unique: dict[str, Job] = {}
    for job in jobs:
        if job.name in unique and unique[job.name] != job:
            raise ValueError(f"two different jobs are both named {job.name!r}")
        unique[job.name] = job
    return unique


def _single_process() -> bool:
    """True unless this process is one rank of several (torchrun, srun, Lightning's launcher)."""
    sizes = (os.environ.get(k, "1") for k in ("WORLD_SIZE", "SLURM_NTASKS", "LOCAL_WORLD_SIZE"))
    return all(int(size) <= 1 for size in sizes if size.isdigit())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class JobClaim:
    """``running.lock`` beside a job's result file: one process runs a job, the others do not.

    Two ``ma2t experiment`` processes on one output folder (e.g. one per core) may share jobs
    (every experiment starts from the vanilla run). The first to reach a job creates the lock
    (``O_EXCL``) with its host and pid; the others move on to jobs nobody holds and come back
    for its result. A lock whose process is gone (same host, pid not alive: a killed run) is
    taken over, so an interrupted experiment still resumes. A lock of another host cannot be
    checked: the waiting process says which file to delete if that host's run is dead.
    """

    poll_s: float = 10.0  # how often a process with nothing else to run looks again

    def __init__(self, done_file: Path) -> None:
        self.lock = done_file.with_name("running.lock")
        self.done_file = done_file
        self.held = False

    def try_acquire(self) -> str:
        """``"held"`` (this process now runs the job), ``"done"`` or ``"busy"`` (held elsewhere)."""
        self.lock.parent.mkdir(parents=True, exist_ok=True)
        host = os.uname().nodename
        while True:
            if self.done_file.exists():
                return "done"
            try:
                fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and owner[0] == host and not _pid_alive(owner[1]):
                    self.lock.unlink(missing_ok=True)  # its process was killed: take it over
                    continue
                return "busy"
            with os.fdopen(fd, "w") as f:
                f.write(f"{host} {os.getpid()}\n")
            if self.done_file.exists():
                # the owner finished between our look and our lock (it writes the result, then
                # releases): without this second look the job would run twice
                self.lock.unlink(missing_ok=True)
                return "done"
            self.held = True
            return "held"

    def owner_text(self) -> str:
        owner = self._owner()
        return f"{owner[0]} pid {owner[1]}" if owner is not None else "another process"

    def _owner(self) -> tuple[str, int] | None:
        try:
            host, pid = self.lock.read_text().split()
            return host, int(pid)
        except (OSError, ValueError):
            return None  # being written, or unreadable: wait and look again

    def release(self) -> None:
        if self.held:
            self.lock.unlink(missing_ok=True)
            self.held = False


def run_jobs(jobs: Sequence[Job], ws: Workspace, log: Any = print) -> dict[str, dict[str, Any]]:
    """Run the jobs not finished yet; returns every job's record by name, in order.

    A job name may appear in several experiments; it runs once. In a single process, each job
    is claimed right before it runs (:class:`JobClaim`): a job another process holds is left to
    it, and this process runs the first later job whose inputs (``needs()``) are finished, so
    parallel experiment processes on one output folder share the work and never run a job
    twice. Under DDP the jobs run strictly in order, the finished ones decided before the
    first runs, so every rank takes the same decisions.
    """
    unique = unique_jobs(jobs)
    index = {name: k for k, name in enumerate(unique, start=1)}
    pending = [name for name, job in unique.items() if not job.done_file(ws).exists()]
    for name in unique:
        if name not in pending:
            log(f"[{index[name]}/{len(unique)}] {_kind(unique[name])} {name}: done, skipped")
    single = _single_process()
    told: set[str] = set()  # the busy jobs already reported
    while pending:
        name, state, claim = (
            (pending[0], "held", None) if not single else _next_job(unique, pending, ws, told, log)
        )
        if name is None:
            time.sleep(JobClaim.poll_s)
            continue
        job, label = unique[name], f"[{index[name]}/{len(unique)}] {_kind(unique[name])} {name}"
        pending.remove(name)
        if state == "done":
            log(f"{label}: done by another process")
            continue
        log(f"{label}: running")
        try:
            job.run(ws)
        finally:
            if claim is not None:  # the lock _next_job took
                claim.release()
        if not job.done_file(ws).exists() and rank_zero_only.rank == 0:
            raise RuntimeError(f"job {name} finished without writing {job.done_file(ws)}")
    if rank_zero_only.rank != 0:
        return {}
    return {name: json.loads(job.done_file(ws).read_text()) for name, job in unique.items()}


def _next_job(
    unique: Mapping[str, Job], pending: list[str], ws: Workspace, told: set[str], log: Any
) -> tuple[str | None, str, JobClaim | None]:
    """The first pending job whose inputs are finished and that is not held elsewhere.

    Returns ``(name, "held", claim)`` with the claim taken, ``(name, "done", claim)`` for a job
    another process finished meanwhile, or ``(None, "busy", None)`` when every runnable job is
    held elsewhere.
    """
    for name in pending:
        if any(dep in pending for dep in unique[name].needs() if dep != name):
            continue  # an input is still to be made, here or by another process
        claim = JobClaim(unique[name].done_file(ws))
        state = claim.try_acquire()
        if state != "busy":
            return name, state, claim
        if name not in told:
            told.add(name)
            log(
                f"{name}: run by {claim.owner_text()}; going on with other jobs "
                f"({claim.lock}: delete it if that run is dead)"
            )
    return None, "busy", None


def _kind(job: Job) -> str:
    return type(job).__name__.removesuffix("Job").lower()


def job_of(ref: str) -> str:
    """``job@epoch-02`` -> ``job``: the job whose run writes that checkpoint."""
    return ref.partition("@")[0]
