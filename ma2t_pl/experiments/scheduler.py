"""Running an experiment's jobs: each exactly once, across ranks and across processes.

A job whose result file exists is skipped. Single processes claim each job right before running
it (:class:`JobClaim`, ``running.lock``), so several experiment commands can share one output
folder and its common jobs; under DDP every rank runs every job in order, the finished ones
decided before the first runs, so all ranks agree.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.experiments.jobs import Job
from ma2t_pl.experiments.workspace import Workspace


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
