"""The warm-start schedule: each sample's last noise is its next start, stored compactly,
inside every budget after the start, and saved and restored bit for bit."""

from __future__ import annotations

import io

import pytest
import torch

from ma2t_pl.adversary import AdversaryConfig, pgd_attack
from ma2t_pl.adversary.norms import per_sample_norm
from ma2t_pl.adversary.warm_start import WarmStartStore, estimate_bytes
from ma2t_pl.lightning_module import WARM_START_KEY, DrivingModule
from ma2t_pl.training_step import step_losses
from tests.adversary.test_pgd import WEIGHTS, budgets, total_loss

P = {"linf": float("inf"), "l2": 2, "l1": 1}
IDS = ["s0", "s1", "s2", "s3"]


def config(norm: str, steps: int = 2, **kwargs) -> AdversaryConfig:
    return AdversaryConfig(points=budgets(norm), steps=steps, schedule="warm_start", **kwargs)


def with_ids(batch, ids=IDS):
    return {**batch, "sample_token": list(ids)}


def attack(model, batch, cfg, store, on_step=None):
    result = pgd_attack(model, batch, cfg, WEIGHTS, on_step, start=store.start(IDS))
    store.update(IDS, result.noise)
    return result


@pytest.mark.parametrize("norm", ["linf", "l2", "l1"])
def test_budgets_hold_after_warm_starts_even_from_noise_outside_the_ball(model, batch, norm):
    cfg = config(norm)
    store = WarmStartStore.for_config(cfg)
    torch.manual_seed(0)
    first = attack(model, batch, cfg, store)
    # every stored entry blown up to three times its budget: the start must be put back
    for sample in IDS:
        store.put(
            sample, {k: v * 3 if v.is_floating_point() else v for k, v in store.get(sample).items()}
        )
    for name, b in cfg.points.items():
        if b.norm == "linf":  # int8 cannot hold more than eps: store a float entry instead
            for i, sample in enumerate(IDS):
                store.memory[sample][name] = (first.noise[name][i] * 3).half()
    seen = []

    def check(step, noise, clean):
        for name, delta in noise.items():
            assert (per_sample_norm(delta, P[norm]) <= cfg.points[name].eps * (1 + 1e-5)).all()
        assert (clean["img"] + noise["img"]).min() >= 0 and (clean["img"] + noise["img"]).max() <= 1
        seen.append(step)

    attack(model, batch, cfg, store, on_step=check)
    assert seen == [0, 1]


@pytest.mark.parametrize("norm", ["linf", "l2"])
def test_the_next_visit_starts_from_the_last_noise_and_climbs_higher(model, batch, norm):
    cfg = config(norm, steps=1)
    store = WarmStartStore.for_config(cfg)
    torch.manual_seed(0)
    cold = attack(model, batch, cfg, store)
    assert len(store) == len(IDS)
    warm = attack(model, batch, cfg, store)
    # the objective at the warm start is the one the last visit ended with (up to int8 / fp16)
    end_of_first = total_loss(model, batch, cold.noise)
    assert warm.objective_history[0] == pytest.approx(end_of_first, rel=0.02)
    assert warm.objective_history[0] > cold.objective_history[0]
    assert total_loss(model, batch, warm.noise) > total_loss(model, batch)


def test_warm_start_training_objective_beats_the_clean_loss(model, batch):
    cfg = config("linf")
    store = WarmStartStore.for_config(cfg)
    for _ in range(2):
        adv = step_losses(model, with_ids(batch), WEIGHTS, cfg, seed=0, store=store).total
    clean = step_losses(model, batch, WEIGHTS).total
    assert float(adv.detach()) > float(clean)


def test_linf_noise_is_stored_as_int8_and_l2_as_float16():
    store = WarmStartStore({"a": "linf", "b": "l2"}, {"a": 0.1, "b": 1.0}, memory_bytes=10**6)
    delta = (torch.rand(2, 50) * 2 - 1) * 0.1
    delta[0, 0] = 0.1
    code = store.encode("a", delta)
    assert code.dtype == torch.int8
    back = store.decode("a", code)
    assert (back - delta).abs().max() <= 0.1 / 254 + 1e-7
    assert back.abs().max() <= 0.1 and back[0, 0] == pytest.approx(0.1)
    assert store.encode("b", delta).dtype == torch.float16
    assert estimate_bytes(10, {"a": 50, "b": 50}, store.norms) == 10 * (50 + 100)


def test_missing_sample_ids_are_named(model, batch):
    cfg = config("linf")
    with pytest.raises(KeyError, match="batch\\['sample_token'\\]"):
        step_losses(model, batch, WEIGHTS, cfg, store=WarmStartStore.for_config(cfg))
    with pytest.raises(ValueError, match="needs a WarmStartStore"):
        step_losses(model, with_ids(batch), WEIGHTS, cfg)


def round_trip(state):
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def test_noise_survives_a_save_and_load_bit_for_bit(model, batch, tmp_path):
    cfg = config("l2")
    store = WarmStartStore.for_config(cfg)
    torch.manual_seed(0)
    attack(model, batch, cfg, store)
    restored = WarmStartStore.for_config(cfg)
    restored.load_state_dict(round_trip(store.state_dict()))
    assert len(restored) == len(IDS)
    for sample in IDS:
        for name, value in store.get(sample).items():
            got = restored.get(sample)[name]
            assert got.dtype == value.dtype and torch.equal(got, value)
    torch.manual_seed(1)
    a = attack(model, batch, cfg, store).noise
    torch.manual_seed(1)
    b = attack(model, batch, cfg, restored).noise
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_entries_beyond_the_memory_bound_go_to_disk_and_into_the_state(model, batch, tmp_path):
    cfg = config("linf", warm_memory_gb=1e-9, warm_spill_dir=str(tmp_path / "spill"))
    store = WarmStartStore.for_config(cfg)
    torch.manual_seed(0)
    attack(model, batch, cfg, store)
    assert store.memory_bytes == 1 and store.nbytes == 0 and store.spilled == set(IDS)
    assert len(list((tmp_path / "spill").iterdir())) == len(IDS)
    state = round_trip(store.state_dict())
    assert set(state["entries"]) == set(IDS)
    big = WarmStartStore.for_config(config("linf"))
    big.load_state_dict(state)
    assert big.spilled == set() and len(big.memory) == len(IDS)
    for sample in IDS:
        assert all(torch.equal(big.get(sample)[k], v) for k, v in store.get(sample).items())


def test_a_state_of_other_budgets_is_refused():
    store = WarmStartStore({"a": "linf"}, {"a": 0.1}, 100)
    state = WarmStartStore({"a": "linf"}, {"a": 0.2}, 100).state_dict()
    with pytest.raises(ValueError, match="resume with the same points"):
        store.load_state_dict(state)


def test_every_rank_applies_every_ranks_batch_in_rank_order():
    store = WarmStartStore({"a": "l2"}, {"a": 1.0}, 10**6)
    other = {"s9": {"a": torch.ones(3).half()}, "s0": {"a": torch.full((3,), 0.5).half()}}
    store.update(["s0"], {"a": torch.zeros(1, 3)}, exchange=lambda mine: [mine, other])
    assert set(store.memory) == {"s0", "s9"}
    assert torch.equal(store.get("s0")["a"], torch.full((3,), 0.5).half())  # rank 1 came last


def test_the_lightning_module_checkpoints_its_store(model, batch):
    cfg = config("linf")
    module = DrivingModule(model, adversary=cfg)
    assert module.warm_start is not None
    torch.manual_seed(0)
    step_losses(model, with_ids(batch), WEIGHTS, cfg, store=module.warm_start)
    checkpoint: dict = {}
    module.on_save_checkpoint(checkpoint)
    fresh = DrivingModule(model, adversary=config("linf"))
    fresh.on_load_checkpoint(round_trip(checkpoint))
    assert fresh.warm_start.state_dict()["entries"].keys() == set(IDS)
    for sample in IDS:
        a, b = module.warm_start.get(sample), fresh.warm_start.get(sample)
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert WARM_START_KEY in checkpoint
