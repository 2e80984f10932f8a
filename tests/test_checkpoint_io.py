"""A checkpoint write that fails (full disk) or is killed leaves the previous checkpoint intact.

The full disk is simulated at the lowest write the checkpoint IO makes: ``os.write`` on a file in
the checkpoint folder writes what still fits, then raises ``OSError(ENOSPC)``, as the kernel does
(writes anywhere else go through). A fit whose disk fills between two checkpoints must stop with
one clear message, keep the last good ``last.ckpt`` byte for byte, leave no partial file, and
resume from it.
"""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from ma2t_pl import checkpoint_io
from ma2t_pl.checkpoint_io import PARTIAL_PREFIX, CheckpointWriteError, atomic_write
from ma2t_pl.cli import console_main
from tests import tiny_fit

REPO = Path(__file__).resolve().parents[1]
_REAL_WRITE = os.write


class FullDisk:
    """``os.write`` for a disk with ``free`` bytes left in ``folder`` (None: not full)."""

    def __init__(self, folder: Path, free: int | None = None) -> None:
        self.folder = folder.resolve()
        self.free = free

    def __call__(self, fd: int, data: Any) -> int:
        try:
            target = Path(os.readlink(f"/proc/self/fd/{fd}"))
        except OSError:
            target = None
        if self.free is None or target is None or self.folder not in target.parents:
            return _REAL_WRITE(fd, data)
        if self.free == 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written = _REAL_WRITE(fd, bytes(memoryview(data)[: self.free]))
        self.free -= written
        return written


def _partials(folder: Path) -> list[Path]:
    return sorted(folder.glob(f"{PARTIAL_PREFIX}*"))


def test_a_full_disk_mid_write_keeps_the_previous_file(tmp_path: Path, monkeypatch):
    target = tmp_path / "ckpts" / "last.ckpt"
    atomic_write(target, b"old checkpoint")
    monkeypatch.setattr(os, "write", FullDisk(target.parent, free=100))
    with pytest.raises(CheckpointWriteError) as err:
        atomic_write(target, bytes(10_000))
    assert err.value.errno == errno.ENOSPC
    assert f"cannot write checkpoint {target}: No space left on device" in str(err.value)
    assert "the file there is unchanged" in str(err.value)
    assert target.read_bytes() == b"old checkpoint"
    assert not _partials(target.parent)


def test_a_first_write_on_a_full_disk_creates_nothing(tmp_path: Path, monkeypatch):
    target = tmp_path / "step=2.ckpt"
    monkeypatch.setattr(os, "write", FullDisk(tmp_path, free=0))
    with pytest.raises(CheckpointWriteError, match="no file was created"):
        atomic_write(target, b"new")
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_mid_write_keeps_the_previous_file(tmp_path: Path, monkeypatch):
    target = tmp_path / "last.ckpt"
    atomic_write(target, b"old")

    def interrupted(fd: int, data: Any) -> int:
        _REAL_WRITE(fd, bytes(memoryview(data)[:3]))
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, b"new checkpoint")
    assert target.read_bytes() == b"old" and not _partials(tmp_path)


_SLOW_WRITER = """
import os, sys, time
from pathlib import Path
from ma2t_pl.checkpoint_io import atomic_write
real = os.write
def slow(fd, data):
    time.sleep(0.05)
    return real(fd, bytes(memoryview(data)[:4096]))
os.write = slow
atomic_write(Path(sys.argv[1]), bytes(4096 * 2000))
"""


def test_a_sigkill_mid_write_leaves_the_previous_file_and_no_name_lightning_resumes(
    tmp_path: Path,
):
    target = tmp_path / "last.ckpt"
    atomic_write(target, b"old")
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(target)],
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        deadline = time.monotonic() + 120
        while not any(p.stat().st_size > 0 for p in _partials(tmp_path)):
            assert proc.poll() is None and time.monotonic() < deadline, "no write started"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert target.read_bytes() == b"old"
    (partial,) = _partials(tmp_path)  # left by the kill: Lightning's last / hpc look-ups
    assert partial.suffix != ".ckpt" and not partial.name.startswith(("last", "hpc_ckpt_"))


def test_every_fit_uses_the_atomic_io_unless_another_is_configured():
    class Custom(checkpoint_io.TorchCheckpointIO):
        pass

    for configured, expected in ((None, checkpoint_io.AtomicCheckpointIO), (Custom(), Custom)):
        trainer = pl.Trainer(accelerator="cpu", logger=False, plugins=configured and [configured])
        checkpoint_io.install(trainer)
        assert type(trainer.strategy.checkpoint_io) is expected


# ------------------------------------------------------------ a fit whose disk fills up
SAVE_EVERY = 2
FULL_FROM_STEP = 3  # the disk fills during step 3: the save after step 4 fails
DISK: FullDisk | None = None


class FillTheDisk(pl.Callback):
    """Leaves 4 KiB free in the checkpoint folder once global step ``FULL_FROM_STEP`` starts,
    and keeps the hash of the ``last.ckpt`` that is on disk at that moment."""

    kept: str | None = None

    def on_train_batch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        if trainer.global_step == FULL_FROM_STEP and DISK is not None:
            last = DISK.folder / "last.ckpt"
            FillTheDisk.kept = hashlib.sha256(last.read_bytes()).hexdigest()
            DISK.free = 4096


OVERRIDES = tiny_fit.overrides(
    "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
    "      init_args: {dirpath: checkpoints, monitor: null, save_top_k: 0, save_last: true,\n"
    f"                  every_n_train_steps: {SAVE_EVERY}}}\n"
    "    - class_path: tests.test_checkpoint_io.FillTheDisk\n"
)


def test_a_full_disk_stops_the_fit_with_one_message_and_the_last_checkpoint_resumes(
    small_dataroot: Path, tmp_path: Path, monkeypatch, capsys
):
    global DISK
    monkeypatch.chdir(tmp_path)
    (tmp_path / "overrides.yaml").write_text(OVERRIDES)
    args = tiny_fit.fit_args("vanilla", small_dataroot, tmp_path, 4, cache=tmp_path / "cache")
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    DISK = FullDisk(folder)
    monkeypatch.setattr(os, "write", DISK)
    try:
        assert console_main(args) == 2
    finally:
        DISK = None
    err = capsys.readouterr().err
    last = folder / "last.ckpt"
    assert "Traceback" not in err
    assert (
        f"ma2t: error: cannot write checkpoint {last}: No space left on device; the file there "
        "is unchanged" in err
    ), err
    assert hashlib.sha256(last.read_bytes()).hexdigest() == FillTheDisk.kept
    assert torch.load(last, weights_only=True)["global_step"] == SAVE_EVERY
    assert sorted(p.name for p in folder.iterdir()) == ["last.ckpt"]  # no partial file

    monkeypatch.setattr(os, "write", _REAL_WRITE)  # space freed: resume
    assert console_main([*args, "--ckpt_path=last"]) == 0
    assert torch.load(last, weights_only=True)["global_step"] == 4
