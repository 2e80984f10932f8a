"""The warm-start schedule's memory: each training sample's final noise of its last visit.

ATTA (Zheng et al., CVPR 2020) starts a sample's inner loop from the perturbation it ended with
the previous time it was trained, so that a few steps per visit accumulate into a strong attack
over the epochs. :class:`WarmStartStore` keeps that noise per sample and per injection point,
keyed by the batch's stable sample ids (``batch["sample_token"]``, :data:`SAMPLE_ID_KEY`).

Compact storage. An l-inf point is stored as int8, ``q = round(127 delta / eps)``, so the
decoded noise is within ``eps / 254`` of the stored one and never outside the cube; an l2 or
l1 point as float16. Entries live on the CPU; a start is decoded onto the batch's device and
projected onto the ball again (float16 rounding can leave a point a hair outside), then
clipped to the point's value range by :func:`~ma2t_pl.adversary.pgd.pgd_attack`.

Memory. A sample of the default UniAD-mini (six 128 x 72 cameras and its four feature points,
all l-inf) takes 207,296 bytes (img 165,888, track_motion 3,136, map_motion 1,024, motion_occ
18,432, motion_plan 18,816); VAD-mini's about 190 kB. The default data's 1,920 training
samples (48 scenes of 40 keyframes) then need about 0.40 GB, 0.80 GB if every point were l2
or l1 (float16): :func:`estimate_bytes`. Once the entries in memory reach ``memory_bytes``
(``AdversaryConfig.warm_memory_gb``, default 2), new samples go to one file per sample in
``spill_dir`` (a temporary folder unless given), read back when the sample comes again.

DDP and resume. A sample's rank changes from epoch to epoch (the distributed shuffle), so every
rank keeps every sample's noise: after each step the ranks exchange their batch's encoded noise
(:meth:`update` with an ``exchange``, one ``all_gather_object``) and apply all of it in rank
order, so the store is the same on every rank at every step. Its :meth:`state_dict` (every entry,
spilled ones included, as plain tensors) goes into the checkpoint with the LightningModule, and a
resumed run starts from the same noise, bit for bit.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.config import AdversaryConfig

SAMPLE_ID_KEY = "sample_token"
"""The batch key holding one stable id (a string) per sample."""
INT8_LEVELS = 127
STATE_FORMAT = 1

Encoded = dict[str, dict[str, Tensor]]
"""sample id -> point -> stored (encoded) noise of that sample."""
Exchange = Callable[[Any], list[Any]]
"""Gathers one object from every rank, in rank order (a single process: ``[obj]``)."""


def sample_ids(batch: Mapping[str, Any]) -> list[str]:
    """The batch's stable sample ids; a clear error if it has none."""
    ids = batch.get(SAMPLE_ID_KEY)
    if not isinstance(ids, (list, tuple)) or not all(isinstance(i, str) for i in ids):
        raise KeyError(
            f"AdversaryConfig.schedule='warm_start' keys each sample's noise by "
            f"batch[{SAMPLE_ID_KEY!r}], a list of stable sample ids (strings); this batch has "
            f"{type(ids).__name__ if ids is not None else 'no such key'}"
        )
    return list(ids)


def estimate_bytes(samples: int, numel: Mapping[str, int], norms: Mapping[str, str]) -> int:
    """Bytes of a full store: ``samples`` samples with ``numel[point]`` noise values per sample
    (1 byte each for l-inf points, 2 for l2 and l1)."""
    return samples * sum(n * (1 if norms[name] == "linf" else 2) for name, n in numel.items())


class WarmStartStore:
    """Each sample's last noise per point (module docstring): encode, decode, spill, save."""

    def __init__(
        self,
        norms: Mapping[str, str],
        eps: Mapping[str, float],
        memory_bytes: int,
        spill_dir: str | Path | None = None,
    ) -> None:
        self.norms = dict(norms)
        self.eps = {name: float(eps[name]) for name in self.norms}
        self.memory_bytes = int(memory_bytes)
        self._spill_dir = None if spill_dir is None else Path(spill_dir)
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.memory: Encoded = {}
        self.spilled: set[str] = set()
        self.nbytes = 0

    @classmethod
    def for_config(cls, config: AdversaryConfig) -> WarmStartStore:
        return cls(
            {name: b.norm for name, b in config.points.items()},
            {name: b.eps for name, b in config.points.items()},
            int(config.warm_memory_gb * 1024**3),
            config.warm_spill_dir,
        )

    def __len__(self) -> int:
        return len(self.memory) + len(self.spilled)

    # -- encoding -----------------------------------------------------------------------------

    def encode(self, name: str, delta: Tensor) -> Tensor:
        delta = delta.detach().float().cpu()
        if self.norms[name] == "linf":
            scaled = delta * (INT8_LEVELS / self.eps[name])
            return scaled.round().clamp(-INT8_LEVELS, INT8_LEVELS).to(torch.int8)
        return delta.to(torch.float16)

    def decode(self, name: str, stored: Tensor) -> Tensor:
        if stored.dtype == torch.int8:
            return stored.float() * (self.eps[name] / INT8_LEVELS)
        return stored.float()

    # -- lookup and update --------------------------------------------------------------------

    def get(self, sample: str) -> dict[str, Tensor] | None:
        """The encoded noise of ``sample`` (None: never stored)."""
        if sample in self.memory:
            return self.memory[sample]
        if sample in self.spilled:
            return torch.load(self._path(sample), weights_only=True)
        return None

    def start(self, samples: Sequence[str]) -> Callable[[str, Tensor, Tensor], Tensor]:
        """The ``start`` of :func:`~ma2t_pl.adversary.pgd.pgd_attack` for a batch of
        ``samples``: the stored noise where a sample has one of the right shape, else the
        random start."""
        entries = [self.get(sample) for sample in samples]

        def start(name: str, clean: Tensor, random: Tensor) -> Tensor:
            rows = list(random.unbind(0))
            for i, entry in enumerate(entries):
                stored = None if entry is None else entry.get(name)
                if stored is not None and stored.shape == clean.shape[1:]:
                    rows[i] = self.decode(name, stored).to(clean.device, clean.dtype)
            return torch.stack(rows)

        return start

    def update(
        self, samples: Sequence[str], noise: Mapping[str, Tensor], exchange: Exchange | None = None
    ) -> None:
        """Store each sample's final ``noise``; with ``exchange``, every rank's batch, in rank
        order, so that every rank holds the same entries."""
        mine = {
            sample: {
                name: self.encode(name, noise[name][i]) for name in self.norms if name in noise
            }
            for i, sample in enumerate(samples)
        }
        for part in [mine] if exchange is None else exchange(mine):
            for sample, entry in part.items():
                self.put(sample, entry)

    def put(self, sample: str, entry: dict[str, Tensor]) -> None:
        size = sum(t.numel() * t.element_size() for t in entry.values())
        if sample in self.memory:
            self.nbytes -= sum(t.numel() * t.element_size() for t in self.memory[sample].values())
        elif sample not in self.spilled and self.nbytes + size > self.memory_bytes:
            self.spilled.add(sample)
        if sample in self.spilled:
            torch.save(entry, self._path(sample))
            return
        self.memory[sample] = entry
        self.nbytes += size

    def _path(self, sample: str) -> Path:
        if self._spill_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="ma2t-warm-start-")
            self._spill_dir = Path(self._tmp.name)
        self._spill_dir.mkdir(parents=True, exist_ok=True)
        return self._spill_dir / f"{hashlib.sha1(sample.encode()).hexdigest()}.pt"

    # -- checkpoint state ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Every entry, spilled ones read back, in a plain form for ``weights_only`` loading."""
        entries = {sample: self.get(sample) for sample in [*self.memory, *sorted(self.spilled)]}
        return {
            "format": STATE_FORMAT,
            "norms": dict(self.norms),
            "eps": dict(self.eps),
            "entries": entries,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(
                f"warm-start state has format {state.get('format')!r}, expected {STATE_FORMAT}"
            )
        if dict(state["norms"]) != self.norms or dict(state["eps"]) != self.eps:
            raise ValueError(
                "the checkpoint's warm-start noise was stored for the budgets "
                f"{dict(state['norms'])} / {dict(state['eps'])}, but AdversaryConfig.points now "
                f"gives {self.norms} / {self.eps}: resume with the same points"
            )
        self.memory, self.spilled, self.nbytes = {}, set(), 0
        for sample, entry in state["entries"].items():
            self.put(sample, dict(entry))
