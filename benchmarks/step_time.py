"""Time of one training step, clean vs MA2T vs each baseline, on the same batch.

A step is what ``DrivingModule.training_step`` does (the same function,
:func:`ma2t_pl.training_step.step_losses`) plus the backward pass and the optimizer step: for
the adversarial methods the PGD inner loop, the forward on the final noise, the optional
clean-loss mix, then ``backward`` and AdamW. The
settings of each method (points, budgets, steps, clean-loss weight) are read from
``ma2t_pl/configs/<method>_<model>.yaml``, so MA2T is K=5 steps on all five points. Every method
trains its own copy of the same starting weights, and the steps are interleaved: each of
``--repeats`` rounds (after ``--warmup`` rounds) runs every method in turn, one untimed step
then one timed step, and a method's time is its median over the rounds. A slow spell of the
machine then hits all methods alike instead of the one that happened to be running. A method's
ratio to the clean step is the median of its per-round ratios, printed with their quartiles
``[x q1 - x q3]`` so the machine's noise is in view next to the figure.

``--precision bf16-mixed`` runs every step, inner loop included, under
``torch.autocast(<device>, dtype=torch.bfloat16)``, and the attack strength (the DWAA-weighted
objective at the final noise minus the clean objective, measured before any timing with a fixed
seed) is printed for float32 and for bf16 side by side. For each method with K > 1 steps, the
time of one inner iteration (``pgd_attack`` with K = 1: forward, gradient to the noise,
projection) gives the step's floor, ``1 + K x inner / clean``: what the step would cost if the
final forward and the parameter update were free; a ratio near it has no waste to remove::

    python -m benchmarks.step_time [--dataroot DIR] [--precision bf16-mixed] [--repeats 5]
        [--model-arg occ_stride=2] [--model-arg history=2]    # from the repository root

Without ``--dataroot`` a 2-scene synthetic dataroot at the default image size is generated in a
temporary folder; the batch is the first train batch of ``NuScenesDataModule`` (batch 4).

Schedules (``--schedules``, default all but ``pgd``, which is the ``ma2t`` row): MA2T's points and
budgets with another inner loop (:mod:`ma2t_pl.adversary.config`), each timed in the same rounds
and printed as its paired ratio to the clean step. ``fgsm_rs``: one step from a random start.
``warm_start``: ``--warm-steps`` K (default 1) steps from the noise the previous step of the same
batch stored, so the timed step is a warm one. ``free``: one replay (forward, backward, noise
step, AdamW) per step, and ``free xm``: the m replays (``--replays``, default 4) one batch gets,
timed as one, whose ratio to the clean step is the epoch-level cost (an epoch of free training
is m replays of every batch, a clean epoch one step per batch). At equal robustness Shafahi et
al. train free for E / m epochs against E epochs of PGD-K, so compare ``free xm`` with the
``ma2t`` row's ratio (both cover a batch E times in all); at equal epochs, with m times it.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from datamodules.datamodule import NuScenesDataModule
from datamodules.spec import DEFAULT_IMAGE_SIZE
from datamodules.synthetic.generate import generate_dataroot
from ma2t_pl.adversary import AdversaryConfig, attack_mode, pgd_attack
from ma2t_pl.adversary.config import SCHEDULES
from ma2t_pl.adversary.free import FreeNoise
from ma2t_pl.adversary.objectives import weighted_total
from ma2t_pl.adversary.warm_start import WarmStartStore
from ma2t_pl.checkpoints import load_model_weights
from ma2t_pl.config_files import load_config
from ma2t_pl.injection import EndToEndModel, NoiseInjector
from ma2t_pl.models.registry import MODELS
from ma2t_pl.training_step import step_losses
from studies.model_args import parse_model_args

METHODS = ("clean", "ma2t", "fat", "p1", "p2", "pinf")


def method_settings(method: str, model: str) -> tuple[AdversaryConfig | None, float]:
    """The adversary and clean-loss weight of the shipped ``<method>_<model>.yaml``."""
    if method == "clean":
        return None, 0.0
    section = load_config(f"{method}_{model}")["model"]
    return AdversaryConfig(**section["adversary"]), float(section.get("clean_loss_weight", 0.0))


def autocast(device: torch.device, bf16: bool) -> contextlib.AbstractContextManager:
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def train_step(
    model: EndToEndModel,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, Any],
    adversary: AdversaryConfig | None,
    clean_weight: float,
    bf16: bool,
    store: WarmStartStore | None = None,
    free: FreeNoise | None = None,
) -> None:
    """``DrivingModule.training_step``'s losses (:func:`step_losses`), backward (and the free
    schedule's noise step, as ``on_after_backward``), AdamW step."""
    weights = dict.fromkeys(model.module_names, 1.0)
    optimizer.zero_grad(set_to_none=True)
    with autocast(batch["img"].device, bf16):
        total = step_losses(
            model, batch, weights, adversary, clean_weight, store=store, free=free
        ).total
    total.backward()
    if free is not None:
        free.ascend()
    optimizer.step()


def inner_step(
    model: EndToEndModel, batch: dict[str, Any], adversary: AdversaryConfig, bf16: bool
) -> None:
    """One PGD iteration: forward with the noise, gradient to the noise only, projection."""
    weights = dict.fromkeys(model.module_names, 1.0)
    with autocast(batch["img"].device, bf16), attack_mode(model, adversary.bn_mode):
        pgd_attack(model, batch, adversary, weights)


def attack_strength(
    model: EndToEndModel, batch: dict[str, Any], adversary: AdversaryConfig, bf16: bool
) -> float:
    """Weighted objective at the attack's final noise minus the clean one (fixed seed)."""
    weights = dict.fromkeys(model.module_names, 1.0)
    torch.manual_seed(0)
    with autocast(batch["img"].device, bf16), attack_mode(model, adversary.bn_mode):
        attack = pgd_attack(model, batch, adversary, weights)
        with torch.no_grad():
            noise = NoiseInjector(set(attack.noise), attack.noise, requires_grad=False)
            adv = float(weighted_total(model(batch, noise=noise).losses, weights))
            clean = float(weighted_total(model(batch).losses, weights))
    return adv - clean


def interleaved_times(
    steps: dict[str, Callable[[], None]], warmup: int, repeats: int
) -> dict[str, list[float]]:
    """Seconds of each step in each of ``repeats`` rounds that run every step in turn.

    In a round each step runs twice and only the second run is timed: a step that directly
    follows another method's (a clean step after five PGD iterations) runs slower, with caches
    and the allocator set up for the other one, which is not how training runs; the untimed run puts the machine into the state of a run of that method.
    """
    times: dict[str, list[float]] = {name: [] for name in steps}
    for round_index in range(warmup + repeats):
        for name, step in steps.items():
            step()
            start = time.perf_counter()
            step()
            if round_index >= warmup:
                times[name].append(time.perf_counter() - start)
    return times


def paired_ratio(times: list[float], clean: list[float]) -> tuple[float, float, float]:
    """Median and quartiles of the per-round ratio to the clean step of the same round.

    Rounds are seconds apart, so a slow spell of a shared machine hits both steps of a round;
    the ratio of two medians taken over different rounds moved by +-0.3 between runs here.
    """
    ratios = sorted(t / c for t, c in zip(times, clean, strict=True))
    if len(ratios) < 2:
        return ratios[0], ratios[0], ratios[0]
    q1, _, q3 = statistics.quantiles(ratios, n=4, method="inclusive")
    return statistics.median(ratios), q1, q3


@contextlib.contextmanager
def dataroot_or_synthetic(dataroot: Path | None) -> Iterator[tuple[Path, str]]:
    if dataroot is not None:
        yield dataroot, "v1.0-trainval"
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = generate_dataroot(
            Path(tmp) / "nuscenes", scenes=2, seed=0, image_size=DEFAULT_IMAGE_SIZE,
            version="v1.0-mini", workers=1, samples_per_scene=4,
        )  # fmt: skip
        yield root, "v1.0-mini"


def first_batch(
    dataroot: Path | None, version: str | None, batch_size: int, history: int = 0
) -> dict[str, Any]:
    with (
        dataroot_or_synthetic(dataroot) as (root, default_version),
        tempfile.TemporaryDirectory() as cache,
    ):
        dm = NuScenesDataModule(
            str(root), version or default_version, batch_size=batch_size, num_workers=0,
            cache_dir=cache, val_scenes=1, history=history,
        )  # fmt: skip
        dm.prepare_data()
        dm.setup("fit")
        return next(iter(dm.train_dataloader()))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataroot", type=Path, help="a nuScenes dataroot (default: synthetic)")
    parser.add_argument("--version", help="table folder (default: v1.0-trainval / v1.0-mini)")
    parser.add_argument("--model", choices=sorted(MODELS), default="uniad_mini")
    parser.add_argument("--checkpoint", type=Path, help="model weights to start from")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--precision", choices=("32-true", "bf16-mixed"), default="32-true")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument(
        "--schedules", nargs="*", choices=[s for s in SCHEDULES if s != "pgd"],
        default=[s for s in SCHEDULES if s != "pgd"],
        help="MA2T with these inner-loop schedules besides its PGD row (none: no schedule rows)",
    )  # fmt: skip
    parser.add_argument("--replays", type=int, default=4, help="m of the free schedule")
    parser.add_argument("--warm-steps", type=int, default=1, help="K of the warm_start schedule")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--model-arg", action="append", default=[], metavar="KEY=VALUE",
        help="a model constructor argument (YAML value), e.g. occ_stride=2 or history=2; "
        "history also sets the data's history",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        model_args = parse_model_args(args.model_arg)
    except ValueError as err:
        parser.error(str(err))
    if args.repeats < 1 or args.warmup < 0:
        parser.error("--repeats must be >= 1 and --warmup >= 0")
    if args.replays < 1 or args.warm_steps < 1:
        parser.error("--replays and --warm-steps must be >= 1")
    methods = ["clean", *[m for m in args.methods if m != "clean"]]
    bf16 = args.precision == "bf16-mixed"
    device = torch.device(args.device)

    history = int(model_args.get("history", 0))
    batch = first_batch(args.dataroot, args.version, args.batch_size, history)
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    torch.manual_seed(0)
    model = MODELS[args.model](**model_args).to(device)
    if args.checkpoint is not None:
        load_model_weights(model, args.checkpoint)
    model.train()
    initial = copy.deepcopy(model.state_dict())
    print(
        f"model {args.model} {model_args or ''}, batch {tuple(batch['img'].shape)}, "
        f"precision {args.precision}, "
        f"device {device}, {torch.get_num_threads()} threads, "
        f"median of {args.repeats} interleaved rounds after {args.warmup} warm-up"
    )

    steps: dict[str, Callable[[], None]] = {}
    labels: dict[str, str] = {}
    strengths: dict[str, str] = {}
    inner_steps: dict[str, int] = {}  # K of the methods timed for their floor
    for method in methods:
        adversary, clean_weight = method_settings(method, args.model)
        model.load_state_dict(initial)
        strength = ""
        if adversary is not None:
            fp32 = attack_strength(model, batch, adversary, bf16=False)
            strength = f"   attack strength fp32 {fp32:+.4f}"
            if bf16:
                low = attack_strength(model, batch, adversary, bf16=True)
                strength += f", bf16 {low:+.4f} ({(low - fp32) / abs(fp32) * 100:+.1f}%)"
        strengths[method] = strength
        own = copy.deepcopy(model)  # each method trains its own copy of the same weights
        optimizer = torch.optim.AdamW(own.parameters(), lr=5e-4)

        def step(m=own, a=adversary, c=clean_weight, o=optimizer) -> None:
            train_step(m, o, batch, a, c, bf16)

        steps[method] = step
        labels[method] = (
            "" if adversary is None else f" (K={adversary.steps}, {len(adversary.points)} pts)"
        )
        if adversary is not None and adversary.steps > 1:
            one = replace(adversary, steps=1)
            inner_steps[method] = adversary.steps
            steps[f"{method} inner"] = lambda m=own, o=one: inner_step(m, batch, o, bf16)

    schedule_rows = []
    ma2t, _ = method_settings("ma2t", args.model)
    for schedule in args.schedules:
        adversary = replace(ma2t, schedule=schedule, replays=args.replays)
        if schedule == "warm_start":
            adversary = replace(adversary, steps=args.warm_steps)
        model.load_state_dict(initial)
        own = copy.deepcopy(model)
        optimizer = torch.optim.AdamW(own.parameters(), lr=5e-4)
        store = WarmStartStore.for_config(adversary) if schedule == "warm_start" else None
        free = FreeNoise(adversary, own) if schedule == "free" else None

        def step(m=own, a=adversary, o=optimizer, s=store, f=free) -> None:
            train_step(m, o, batch, a, 0.0, bf16, store=s, free=f)

        name = f"ma2t {schedule}"
        steps[name] = step
        labels[name] = f" (K={adversary.inner_steps})" if schedule != "free" else " (1 replay)"
        schedule_rows.append(name)
        if schedule == "free":

            def epoch_share(step=step, m=args.replays) -> None:
                for _ in range(m):
                    step()

            steps[f"{name} x{args.replays}"] = epoch_share
            labels[f"{name} x{args.replays}"] = " (a batch's m)"
            schedule_rows.append(f"{name} x{args.replays}")

    rounds = interleaved_times(steps, args.warmup, args.repeats)
    results = {name: statistics.median(values) for name, values in rounds.items()}
    for method in methods:
        ratio, q1, q3 = paired_ratio(rounds[method], rounds["clean"])
        spread = "" if method == "clean" else f" [x{q1:.2f}-x{q3:.2f}]"
        strength = strengths[method]
        if method in inner_steps:
            inner = results[f"{method} inner"]
            inner_ratio, _, _ = paired_ratio(rounds[f"{method} inner"], rounds["clean"])
            floor = 1 + inner_steps[method] * inner_ratio
            strength += f"   inner step {inner:.3f} s, floor x{floor:.2f}"
        print(
            f"{method:>6}{labels[method]:<16} {results[method]:8.3f} s  x{ratio:5.2f}{spread}"
            f"{strength}",
            flush=True,
        )
    for name in schedule_rows:
        ratio, q1, q3 = paired_ratio(rounds[name], rounds["clean"])
        note = "   epoch-level: a free epoch / a clean epoch" if " x" in name else ""
        print(
            f"{name:>16}{labels[name]:<17} {results[name]:8.3f} s  x{ratio:5.2f}"
            f" [x{q1:.2f}-x{q3:.2f}]{note}",
            flush=True,
        )


if __name__ == "__main__":
    main()
