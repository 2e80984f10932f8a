"""The paper's experiments as resumable commands: presets, jobs, the catalogue and its tables."""

from ma2t_pl.experiments.catalogue import EXPERIMENTS, get_experiment
from ma2t_pl.experiments.experiment import Experiment, TableSpec
from ma2t_pl.experiments.jobs import EvalJob, TrainJob, TransferJob
from ma2t_pl.experiments.presets import PRESETS, Preset, Schedule, get_preset
from ma2t_pl.experiments.scheduler import run_jobs
from ma2t_pl.experiments.workspace import Workspace

__all__ = [
    "EXPERIMENTS",
    "PRESETS",
    "EvalJob",
    "Experiment",
    "Preset",
    "Schedule",
    "TableSpec",
    "TrainJob",
    "TransferJob",
    "Workspace",
    "get_experiment",
    "get_preset",
    "run_jobs",
]
