"""Exact resume from every checkpoint a fit writes: two corrections to Lightning (2.6).

**End-of-epoch checkpoints** (``ModelCheckpoint`` at ``on_train_epoch_end``, the stock configs'
``last.ckpt``) are written after the fit loop counted the epoch *processed* and before it
counted it *completed*. An epoch-based fit (``max_steps: -1``) resumes from them correctly, but
one with ``max_steps`` is always "restarting" (``FitLoop.restarting``), takes the epoch for
unfinished, and its epoch loop, whose batch counters still say "4 of 4", trains one more batch
inside the finished epoch (the next epoch's first, already on the next shuffle), then counts the
epoch done and starts the one after: the rest of the resumed epoch follows the shuffle of
``seed + epoch + 1`` and every later epoch boundary is off by one batch (with validation at the
epoch end the resumed epoch replays the previous epoch's shuffle instead). :func:`normalise`
rewrites such a checkpoint's loop state, as it is read, into the state the uninterrupted fit
holds when it starts the next epoch (epoch completed, the epoch loop's per-epoch counters at
zero), which both kinds of fit resume from exactly. Nothing else in the checkpoint changes.

**SLURM's hpc checkpoint** is written by Lightning's SIGUSR1 handler wherever the signal lands:
mid-step (the batch in flight counts as fetched, so a resumed run skips it; a signal inside
``optimizer.step`` can even save half-updated moments), or mid-validation. :class:`DeferredSignal`
takes over Lightning's handler for the fit, records the signal and runs Lightning's handler at
the next point where a checkpoint is exact: the end of a training batch (the state Lightning's
``every_n_train_steps`` checkpoints hold), of a validation run, of an epoch or of training.
Under DDP the ranks agree at every batch end (one all-reduce of a flag) so all of them
save at the same step, as ``trainer.save_checkpoint`` needs. Later signals of the same fit are
ignored: the job is being requeued.

:class:`~ma2t_pl.lightning_module.DrivingModule` applies both, so every config has them.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, MutableMapping
from types import FrameType
from typing import Any

import torch

Handler = Callable[[int, FrameType | None], Any]

_FIT = "fit_loop"
_EPOCH = "epoch_progress"
_PER_EPOCH = (  # the epoch loop's progress trackers that start every epoch at zero
    "epoch_loop.batch_progress",
    "epoch_loop.scheduler_progress",
    "epoch_loop.automatic_optimization.optim_progress",
    "epoch_loop.manual_optimization.optim_step_progress",
)
_VAL = "epoch_loop.val_loop.batch_progress"


def saved_at_epoch_end(checkpoint: MutableMapping[str, Any]) -> bool:
    """Whether ``checkpoint`` was written between the fit loop's epoch *processed* and
    *completed* counts (``on_train_epoch_end``, or validation run from it)."""
    progress = checkpoint.get("loops", {}).get(_FIT, {}).get(_EPOCH)
    if not progress:
        return False
    return all(
        progress[part]["ready"] == progress[part]["started"] == progress[part]["processed"]
        and progress[part]["completed"] == progress[part]["processed"] - 1
        for part in ("total", "current")
    )


def _zero(tracker: MutableMapping[str, Any]) -> None:
    for key, value in tracker.items():
        if isinstance(value, MutableMapping):
            _zero(value)
        elif isinstance(value, bool):
            tracker[key] = False
        elif isinstance(value, int):
            tracker[key] = 0


def normalise(checkpoint: MutableMapping[str, Any]) -> bool:
    """Turn an end-of-epoch checkpoint's loop state into that of the next epoch's start.

    The fit loop's epoch counts become completed; the epoch loop's per-epoch (``current``)
    batch, scheduler and optimizer counts go to zero with ``is_last_batch`` false, and the val
    loop's batch counts too, as ``_TrainingEpochLoop.reset`` leaves them when an epoch starts;
    the ``total`` counts, the global step and everything outside ``loops`` stay. Returns whether
    the checkpoint was changed (only one saved at an epoch end is).
    """
    if not saved_at_epoch_end(checkpoint):
        return False
    fit = checkpoint["loops"][_FIT]
    for part in ("total", "current"):
        fit[_EPOCH][part]["completed"] = fit[_EPOCH][part]["processed"]
    for name in _PER_EPOCH:
        tracker = fit.get(name)
        if not tracker:
            continue
        if "current" in tracker:  # batch / scheduler / step progress
            _zero(tracker["current"])
        else:  # optimizer progress: {"optimizer": {"step": {...}, "zero_grad": {...}}}
            for sub in tracker.get("optimizer", {}).values():
                _zero(sub["current"])
        if "is_last_batch" in tracker:
            tracker["is_last_batch"] = False
    if fit.get(_VAL):
        _zero(fit[_VAL])
    return True


class DeferredSignal:
    """Holds Lightning's requeue signal (SLURM ``SIGUSR1``) until the fit is at an exact point.

    :meth:`install` (at ``on_train_start``) replaces the handler Lightning registered for the
    signal, if it registered one; :meth:`at_safe_point` runs it once the signal came (on every
    rank at the same step under DDP); :meth:`uninstall` puts it back.
    """

    def __init__(self, signum: int = signal.SIGUSR1) -> None:
        self.signum = signum
        self.original: Handler | None = None
        self.pending: tuple[int, FrameType | None] | None = None
        self.handled = False

    @staticmethod
    def is_lightning_handler(handler: Any) -> bool:
        try:
            from lightning.pytorch.trainer.connectors.signal_connector import _HandlersCompose
        except ImportError:  # another Lightning layout: leave its handlers alone
            return False
        return isinstance(handler, _HandlersCompose)

    def install(self, trainer: Any) -> None:
        self.pending, self.handled, self.original = None, False, None
        signum = self._requeue_signal(trainer)
        if signum is None:
            return
        current = signal.getsignal(signum)
        if not self.is_lightning_handler(current):
            return
        self.signum = signum
        self.original = current
        signal.signal(signum, self._record)

    def uninstall(self) -> None:
        if self.original is not None and signal.getsignal(self.signum) == self._record:
            signal.signal(self.signum, self.original)
        self.original = None

    def _requeue_signal(self, trainer: Any) -> int | None:
        if (
            not hasattr(signal, "SIGUSR1")
            or threading.current_thread() is not threading.main_thread()
        ):
            return None  # Windows, or a fit outside the main thread: Lightning sets no handler
        try:
            from lightning.fabric.plugins.environments import SLURMEnvironment

            environment = trainer._accelerator_connector.cluster_environment
        except (ImportError, AttributeError):
            return int(signal.SIGUSR1)
        if isinstance(environment, SLURMEnvironment) and environment.requeue_signal is not None:
            return int(environment.requeue_signal)
        return int(signal.SIGUSR1)

    def _record(self, signum: int, frame: FrameType | None) -> None:
        if not self.handled:
            self.pending = (signum, frame)

    def at_safe_point(self, trainer: Any) -> bool:
        """Run the held handler if a signal came to this rank or, under DDP, to any rank.

        Every rank calls this at the same points of a fit (batch, validation, epoch and training
        ends), so the all-reduce of the flag pairs up.
        """
        if self.original is None or self.handled:
            return False
        pending = self.pending is not None
        if getattr(trainer, "world_size", 1) > 1:
            flag = torch.tensor(float(pending), device=trainer.strategy.root_device)
            pending = bool(trainer.strategy.reduce(flag, reduce_op="sum").item() > 0)
        if not pending:
            return False
        signum, frame = self.pending or (self.signum, None)
        self.pending, self.handled = None, True
        self.original(signum, frame)
        return True
