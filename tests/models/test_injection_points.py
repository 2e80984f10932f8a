"""Every injection point of both mini models: exact no-op at zero, downstream-only effect, gradients.

For each point, the outputs it may change are listed by hand from the pipeline order; noise
there must change those and leave every other output bit-identical.
"""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.injection import EndToEndModel, NoiseInjector
from tests.fake_batch import make_batch
from tests.models.model_checks import COARSE_GRID, small_model

DET = ("det_boxes", "det_scores")
MOTION = ("motion_trajs", "motion_scores")
VAD_MAP = ("map_seg", "map_vectors", "map_vector_scores")
# the traffic-rule and lead queries read the BEV
RULES = ("stop_rule_logits", "stop_line_ahead", "lead_logit", "lead_gap", "lead_speed")

# point -> float outputs downstream of it (everything else must stay identical)
DOWNSTREAM: dict[str, dict[str, tuple[str, ...]]] = {
    "uniad_mini": {
        "img": (*DET, "map_seg", *MOTION, "occ_logits", *RULES, "plan_traj"),
        "track_motion": (*MOTION, "occ_logits", "plan_traj"),
        "map_motion": (*MOTION, "occ_logits", "plan_traj"),
        "motion_occ": ("occ_logits",),
        "motion_plan": ("plan_traj",),
    },
    "vad_mini": {
        "img": (*DET, *VAD_MAP, *MOTION, *RULES, "plan_traj"),
        "det": (*MOTION, "plan_traj"),
        "map": (*MOTION, "plan_traj"),
        "motion": ("plan_traj",),
        "plan": ("plan_traj",),
    },
}
CASES = [(model, point) for model, points in DOWNSTREAM.items() for point in points]


@pytest.fixture(scope="module")
def models() -> dict[str, EndToEndModel]:
    return {name: small_model(name, grid=COARSE_GRID) for name in DOWNSTREAM}


@pytest.fixture(scope="module")
def batch() -> dict:
    return make_batch(2, grid=COARSE_GRID)


def gaussian_init(name: str, x: torch.Tensor) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return 0.3 * torch.randn(x.shape, generator=g, dtype=x.dtype).to(x.device)


@pytest.mark.parametrize("name", list(DOWNSTREAM))
def test_declared_points_are_the_ones_passed_in_order(name: str, models: dict, batch: dict) -> None:
    model = models[name]
    noise = NoiseInjector()
    model(batch, noise=noise)
    assert noise.seen == [p.name for p in model.injection_points] == list(DOWNSTREAM[name])
    assert {p.feeds for p in model.injection_points} <= set(model.module_names)


@pytest.mark.parametrize(("name", "point"), CASES)
def test_zero_noise_is_exactly_no_noise(name: str, point: str, models: dict, batch: dict) -> None:
    model = models[name]
    clean = model(batch)
    zero = model(batch, noise=NoiseInjector({point}))
    for key, value in clean.outputs.items():
        assert torch.equal(value, zero.outputs[key]), key


@pytest.mark.parametrize(("name", "point"), CASES)
def test_noise_changes_only_downstream_outputs(
    name: str, point: str, models: dict, batch: dict
) -> None:
    model = models[name]
    clean = model(batch).outputs
    noisy = model(batch, noise=NoiseInjector({point}, init=gaussian_init)).outputs
    downstream = DOWNSTREAM[name][point]
    for key, value in clean.items():
        if key in downstream:
            assert not torch.allclose(value, noisy[key]), f"{point} noise did not reach {key}"
        elif key not in ("det_labels", "map_vector_labels", "plan_trajs_per_command"):
            assert torch.equal(value, noisy[key]), f"{point} noise leaked upstream into {key}"
    # argmax outputs follow their scores, the per-command plans follow plan_traj
    for key, source in (("det_labels", "det_scores"), ("map_vector_labels", "map_vector_scores")):
        if key in clean and source not in downstream:
            assert torch.equal(clean[key], noisy[key]), key


@pytest.mark.parametrize(("name", "point"), CASES)
def test_noise_gradient_from_the_fed_loss(name: str, point: str, models: dict, batch: dict) -> None:
    model = models[name]
    noise = NoiseInjector({point})
    out = model(batch, noise=noise)
    fed = model.point(point).feeds
    grad = torch.autograd.grad(out.losses[fed], noise.noise[point])[0]
    assert torch.isfinite(grad).all()
    assert grad.abs().sum() > 0, f"{fed} loss has no gradient at {point}"
