"""The paper's experiments by name: each a function of the preset that lists its jobs and tables.

They are built per table family (:mod:`~ma2t_pl.experiments.paper_tables`,
:mod:`~ma2t_pl.experiments.ablations`, :mod:`~ma2t_pl.experiments.robustness`) from the shared
job builders of :mod:`~ma2t_pl.experiments.experiment`. Every evaluation of a trained model uses
the paper's attack (PGD-linf, budget 0.2 in the paper's units, 5 steps) unless the experiment is
about attacks.

=============  ===========================================================================
experiment     what it trains and evaluates
=============  ===========================================================================
quickstart     vanilla UniAD-mini (short), MA2T fine-tune; clean and PGD-linf
main-table     vanilla, vanilla fine-tune, F-AT, P1, P2, Pinf, MA2T per model and seed;
               every white-box attack (Table I) and black-box transfer (Table II)
epochs         MA2T with a checkpoint per epoch, 0 (vanilla) to ``max_epochs``
budgets        one point's budget scaled (0 = point off) with the others at default
points         noise at one point only (w/) and at all but one (w/o)
dwaa           DWAA off, the paper's rule, the reference code's rule
objective      total loss, sub-loss, plan loss as the inner objective
freeze         MA2T with one module's parameters frozen
corruptions    vanilla, Pinf and MA2T under the six natural corruptions
adaptive       vanilla, Pinf and MA2T under the three adaptive attacks
=============  ===========================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ma2t_pl.experiments.ablations import budgets, dwaa, epochs, freeze, objective, points
from ma2t_pl.experiments.experiment import Experiment
from ma2t_pl.experiments.paper_tables import main_table, quickstart
from ma2t_pl.experiments.presets import Preset
from ma2t_pl.experiments.robustness import adaptive, corruptions

EXPERIMENTS: dict[str, Callable[[Preset], Experiment]] = {
    "quickstart": quickstart,
    "main-table": main_table,
    "epochs": epochs,
    "budgets": budgets,
    "points": points,
    "dwaa": dwaa,
    "objective": objective,
    "freeze": freeze,
    "corruptions": corruptions,
    "adaptive": adaptive,
}


def get_experiment(name: str, preset: Preset) -> Experiment:
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}, all")
    return EXPERIMENTS[name](preset)


def workspace_root(out: Path | None, preset: Preset) -> Path:
    return Path(out) if out is not None else Path("experiments") / preset.name
