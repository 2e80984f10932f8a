"""Parallel experiment processes on one output folder share the jobs and run each once."""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from ma2t_pl.experiments import get_preset
from ma2t_pl.experiments.scheduler import JobClaim, run_jobs
from ma2t_pl.experiments.workspace import Workspace


@dataclass(frozen=True)
class CountingJob:
    """A job that records each run and writes its result file."""

    name: str
    runs: Path
    inputs: tuple[str, ...] = ()

    def needs(self) -> set[str]:
        return set(self.inputs)

    def done_file(self, ws: Workspace) -> Path:
        return ws.root / self.name / "done.json"

    def run(self, ws: Workspace) -> None:
        with self.runs.open("a") as f:
            f.write(f"{self.name}\n")
        self.done_file(ws).parent.mkdir(parents=True, exist_ok=True)
        self.done_file(ws).write_text(json.dumps({"name": self.name}))


@pytest.fixture
def single_process(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in ("WORLD_SIZE", "SLURM_NTASKS", "LOCAL_WORLD_SIZE"):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setattr(JobClaim, "poll_s", 0.05)


def _workspace(tmp_path: Path) -> Workspace:
    return Workspace(tmp_path / "out", get_preset("tiny"))


def test_a_job_another_live_process_runs_is_waited_for_not_rerun(tmp_path, single_process):
    ws = _workspace(tmp_path)
    job = CountingJob("vanilla", tmp_path / "runs.txt")
    owner = subprocess.Popen(["sleep", "30"])
    try:
        lock = job.done_file(ws).with_name("running.lock")
        lock.parent.mkdir(parents=True)
        lock.write_text(f"{os.uname().nodename} {owner.pid}\n")
        result: dict = {}
        waiter = threading.Thread(
            target=lambda: result.update(run_jobs([job], ws, log=lambda _: None))
        )
        waiter.start()
        time.sleep(0.3)
        assert waiter.is_alive() and not (tmp_path / "runs.txt").exists()
        job.run(ws)  # the other process finishes the job
        lock.unlink()
        waiter.join(timeout=10)
        assert not waiter.is_alive()
        assert (tmp_path / "runs.txt").read_text() == "vanilla\n"  # ran once, by the owner
        assert result["vanilla"] == {"name": "vanilla"}
    finally:
        owner.kill()
        owner.wait()


def test_the_lock_of_a_killed_run_is_taken_over_and_released(tmp_path, single_process):
    ws = _workspace(tmp_path)
    job = CountingJob("vanilla", tmp_path / "runs.txt")
    dead = subprocess.Popen(["true"])
    dead.wait()
    lock = job.done_file(ws).with_name("running.lock")
    lock.parent.mkdir(parents=True)
    lock.write_text(f"{os.uname().nodename} {dead.pid}\n")
    run_jobs([job], ws, log=lambda _: None)
    assert (tmp_path / "runs.txt").read_text() == "vanilla\n"
    assert not lock.exists()


def test_two_parallel_workers_share_the_jobs_without_running_one_twice(tmp_path, single_process):
    ws = _workspace(tmp_path)
    runs = tmp_path / "runs.txt"
    jobs = [CountingJob(f"job{i}", runs) for i in range(20)]
    workers = [threading.Thread(target=run_jobs, args=(jobs, ws, lambda _: None)) for _ in "ab"]
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=30)
    assert sorted(runs.read_text().split()) == sorted(j.name for j in jobs)


def test_a_job_finished_between_the_look_and_the_lock_is_not_run_again(tmp_path):
    """The owner writes its result and releases the lock right after this process looked for
    the result and before it created the lock: the claim must see the result, not the job."""

    class FinishesAfterFirstLook:
        def __init__(self, path: Path) -> None:
            self.path, self.looks = path, 0

        def exists(self) -> bool:
            self.looks += 1
            return self.looks > 1

        def with_name(self, name: str) -> Path:
            return self.path.with_name(name)

    claim = JobClaim(FinishesAfterFirstLook(tmp_path / "job" / "done.json"))  # type: ignore[arg-type]
    assert claim.try_acquire() == "done"
    assert not claim.held and not claim.lock.exists()


def test_a_held_job_is_left_to_its_owner_while_independent_jobs_run(tmp_path, single_process):
    """The worker runs the jobs nobody holds, and what needs the held job only after it."""
    ws = _workspace(tmp_path)
    runs = tmp_path / "runs.txt"
    held = CountingJob("held", runs)
    jobs = [
        held,
        CountingJob("after_held", runs, inputs=("held",)),
        CountingJob("free1", runs),
        CountingJob("free2", runs, inputs=("free1",)),
    ]
    runs.touch()
    owner = subprocess.Popen(["sleep", "30"])
    try:
        lock = held.done_file(ws).with_name("running.lock")
        lock.parent.mkdir(parents=True)
        lock.write_text(f"{os.uname().nodename} {owner.pid}\n")
        worker = threading.Thread(target=run_jobs, args=(jobs, ws, lambda _: None))
        worker.start()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and runs.read_text().split() != ["free1", "free2"]:
            time.sleep(0.05)
        assert runs.read_text().split() == ["free1", "free2"]  # did not wait for "held"
        assert worker.is_alive()  # "after_held" waits for its input
        held.run(ws)  # the owner finishes
        lock.unlink()
        worker.join(timeout=10)
        assert not worker.is_alive()
        assert runs.read_text().split() == ["free1", "free2", "held", "after_held"]
    finally:
        owner.kill()
        owner.wait()
