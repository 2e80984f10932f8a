"""Checkpoint files that a failed or killed write cannot damage, and clear errors reading them.

Lightning's ``TorchCheckpointIO`` writes a local checkpoint into the system's temporary folder
and moves it over the target; when that folder is on another filesystem (a node-local ``/tmp``,
checkpoints on shared storage) the move copies into the target in place, so a full disk or a
kill during the copy leaves a truncated ``last.ckpt`` where the previous good one was.
:class:`AtomicCheckpointIO` writes beside the target (``.ma2t-partial-<hex>``, a name Lightning's
``last`` / ``hpc`` look-ups never match), syncs it to disk and renames it over the target, so the
target is always either the old file or the complete new one. A write that fails removes its
partial file and raises :class:`CheckpointWriteError`, naming the file and saying it is unchanged.

Reading goes through :func:`ma2t_pl.checkpoints.load_checkpoint`: a truncated or foreign file is
one clear error naming it, not a deserialiser's traceback.

:meth:`ma2t_pl.lightning_module.DrivingModule.setup` installs it (:func:`install`) in place of
Lightning's default, so every fit, validate and test has it; a checkpoint IO the user configured
is left alone. Remote paths (``s3://`` and the like) keep Lightning's own handling.
"""

from __future__ import annotations

import os
import secrets
from io import BytesIO
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins import TorchCheckpointIO

from ma2t_pl.checkpoints import load_checkpoint

PARTIAL_PREFIX = ".ma2t-partial-"
_CHUNK = 1 << 24  # bytes per os.write call


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (disk full, no permission); its target is unchanged."""


def _is_local(path: Any) -> bool:
    return "://" not in str(path) or str(path).startswith("file://")


def _write_all(fd: int, data: memoryview) -> None:
    while data:
        written = os.write(fd, data[:_CHUNK])
        data = data[written:]


def _write_error(path: Path, err: OSError, what: str) -> CheckpointWriteError:
    error = CheckpointWriteError(f"cannot write checkpoint {path}: {what}")
    error.errno = err.errno
    return error


def atomic_write(path: Path, data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` through a synced partial file in the same folder and a rename.

    A kill (SIGKILL, power) during the write leaves ``path`` as it was and, at worst, a
    ``.ma2t-partial-*`` file beside it; any other failure removes the partial file.
    """
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _write_error(path, err, f"cannot create its folder ({err})") from err
    partial = folder / f"{PARTIAL_PREFIX}{secrets.token_hex(8)}"
    try:
        fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            _write_all(fd, memoryview(data))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(partial, path)
    except BaseException as err:  # a full disk, or an interrupt: never leave the partial file
        partial.unlink(missing_ok=True)
        if not isinstance(err, OSError):
            raise
        state = "the file there is unchanged" if path.exists() else "no file was created"
        reason = err.strerror or str(err)
        raise _write_error(
            path,
            err,
            f"{reason}; {state} (free space or set another checkpoint folder, then resume)",
        ) from err
    try:  # make the rename itself durable; not every filesystem can sync a folder
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` with atomic local writes and one-line read errors."""

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None or not _is_local(path):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        buffer = BytesIO()
        torch.save(checkpoint, buffer)  # serialise first: a bad object fails before any write
        atomic_write(Path(str(path).removeprefix("file://")), buffer.getbuffer())

    def load_checkpoint(
        self, path: Any, map_location: Any = "cpu", weights_only: bool | None = None
    ) -> dict[str, Any]:
        if not _is_local(path):
            return super().load_checkpoint(path, map_location, weights_only)
        local = Path(str(path).removeprefix("file://"))
        return load_checkpoint(local, map_location=map_location, weights_only=weights_only)


def install(trainer: Any) -> None:
    """Use :class:`AtomicCheckpointIO` for ``trainer`` unless another IO was configured."""
    strategy = trainer.strategy
    if type(strategy.checkpoint_io) is TorchCheckpointIO:
        strategy.checkpoint_io = AtomicCheckpointIO()
