"""Camera attacks in the closed loop: the model sees attacked images within the budget at every
step, the drive changes, runs repeat exactly in any number of workers, and bad values are one line."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from datamodules.spec import CAMERA_NAMES
from ma2t_pl.cli import console_main, main
from ma2t_pl.closed_loop.attacks import CameraAttackSpec, parse_attack
from ma2t_pl.closed_loop.policies import ExpertPolicy, ModelPolicy
from ma2t_pl.closed_loop.route_setup import build_route
from ma2t_pl.closed_loop.routes import SMOKE_ROUTES
from ma2t_pl.closed_loop.runner import PolicySpec
from ma2t_pl.closed_loop.simulator import ClosedLoop
from ma2t_pl.evaluation.threat import default_image_eps
from ma2t_pl.evaluation.universal import UniversalPerturbation, load_uap, save_uap
from tests.conftest import SMALL_IMAGE_SIZE
from tests.tiny_checkpoint import tiny_model, write_tiny_checkpoint

W, H = SMALL_IMAGE_SIZE
SHAPE = (len(CAMERA_NAMES), 3, H, W)
EPS = 8 / 255


def uap_file(path: Path, delta: torch.Tensor, norm: str = "linf", eps: float = EPS) -> Path:
    uap = UniversalPerturbation(
        delta=delta,
        norm=norm,
        eps=eps,
        settings={"objective": "plan_l2", "seed": 0},
        surrogate={"checkpoint": "surrogate.ckpt", "sha256": "0" * 64},
        data={"split": "train"},
        held_out={},
    )
    return save_uap(uap, path)


def random_uap(path: Path, shape: tuple[int, ...] = SHAPE) -> Path:
    g = torch.Generator().manual_seed(1)
    return uap_file(path, EPS * torch.sign(torch.randn(shape, generator=g)))


@pytest.fixture(scope="module")
def short_route():
    route = build_route(SMOKE_ROUTES[1])
    return dataclasses.replace(route, points=route.points[:25])  # 24 m: 3 keyframes or more


class Seen(ModelPolicy):
    """A model policy that keeps every keyframe's clean images, its plans, and (by a hook on the
    backbone) every image batch the model itself read, tagged with its keyframe."""

    def __init__(self, model, attack=None) -> None:
        super().__init__(model, "seen", attack)
        self.clean: list[np.ndarray] = []
        self.plans: list[np.ndarray] = []
        self.read: list[tuple[int, torch.Tensor]] = []
        model.backbone.register_forward_pre_hook(self._hook)

    def _hook(self, module, args) -> None:
        self.read.append((len(self.clean) - 1, args[0].detach().clone()))

    def plan(self, obs):
        self.clean.append(obs.batch["img"].copy())
        self.plans.append(super().plan(obs))
        return self.plans[-1]


def drive(route, text: str | None, tmp_path: Path) -> Seen:
    attack = None
    if text is not None:
        attack = parse_attack(text.replace("FILE", str(random_uap(tmp_path / "u.pt")))).build(SHAPE)
    policy = Seen(tiny_model(), attack)
    ClosedLoop(route, image_size=SMALL_IMAGE_SIZE).run(policy)
    return policy


@pytest.fixture(scope="module")
def clean_drive(short_route, tmp_path_factory: pytest.TempPathFactory) -> Seen:
    return drive(short_route, None, tmp_path_factory.mktemp("clean"))


@pytest.mark.parametrize(
    ("text", "norm", "eps"),
    [
        ("uap:FILE", "linf", EPS),
        ("pgd_linf:steps=2", "linf", EPS),
        pytest.param(
            "pgd_l2:steps=2", "l2", default_image_eps("l2", SHAPE), marks=pytest.mark.slow
        ),
        ("corruption:snow:2", None, None),
    ],
)
def test_an_attacked_drive_differs_and_every_image_the_model_reads_is_in_budget(
    short_route, clean_drive, tmp_path: Path, text, norm, eps
):
    attacked = drive(short_route, text, tmp_path)
    assert len(attacked.clean) == len(clean_drive.clean) >= 3
    # the first keyframe is the same state: its plan moves under the attack
    assert np.array_equal(attacked.clean[0], clean_drive.clean[0])
    assert not np.allclose(attacked.plans[0], clean_drive.plans[0], atol=1e-6)
    keyframes = {k for k, _ in attacked.read}
    assert keyframes == set(range(len(attacked.clean)))
    # PGD: the clean image, K steps, the last iterate, then the plan; the others: the plan
    per_keyframe = 2 + 3 if text.startswith("pgd") else 1
    assert len(attacked.read) == per_keyframe * len(attacked.clean)
    for k, img in attacked.read:
        base = torch.from_numpy(attacked.clean[k])
        assert img.shape == base.shape and img.min() >= 0.0 and img.max() <= 1.0
        if norm is not None:
            p = math.inf if norm == "linf" else 2.0
            assert torch.linalg.vector_norm((img - base).flatten(), ord=p) <= eps * (1 + 1e-5)
    if not text.startswith("pgd"):  # PGD keeps the clean image where no iterate does more harm
        assert all(
            not torch.equal(img, torch.from_numpy(attacked.clean[k])) for k, img in attacked.read
        )


def test_white_box_pgd_moves_the_plan_away_from_the_experts(short_route, tmp_path: Path):
    loop = ClosedLoop(short_route, image_size=SMALL_IMAGE_SIZE)
    model = tiny_model()
    obs = loop.observe(0, ModelPolicy(model))
    expert = ExpertPolicy().plan(obs)
    clean = ModelPolicy(model).plan(obs)
    pgd = ModelPolicy(model, attack=parse_attack("pgd_linf:steps=3").build(SHAPE)).plan(obs)
    assert (
        np.linalg.norm(pgd - expert, axis=1).mean() > np.linalg.norm(clean - expert, axis=1).mean()
    )


def test_corruptions_repeat_at_a_keyframe_and_change_between_keyframes(short_route):
    loop = ClosedLoop(short_route, image_size=SMALL_IMAGE_SIZE)
    policy = ModelPolicy(tiny_model())
    obs = loop.observe(0, policy)
    batch = {"img": torch.from_numpy(obs.batch["img"])}
    attack = parse_attack("corruption:gaussian_noise:1", seed=5).build(SHAPE)
    first = attack(policy.model, batch, obs)
    assert torch.equal(first, attack(policy.model, batch, obs))
    later = dataclasses.replace(obs, keyframe=1)
    assert not torch.equal(first, attack(policy.model, batch, later))
    other_seed = parse_attack("corruption:gaussian_noise:1", seed=6).build(SHAPE)
    assert not torch.equal(first, other_seed(policy.model, batch, obs))


def test_a_temporal_model_reads_its_previous_attacked_images(short_route, tmp_path: Path):
    model = tiny_model(history=1)
    attack = parse_attack(f"uap:{random_uap(tmp_path / 'u.pt')}").build(SHAPE)
    policy = ModelPolicy(model, attack=attack)
    fed = []
    model.register_forward_pre_hook(lambda m, args: fed.append(dict(args[0])))
    ClosedLoop(short_route, image_size=SMALL_IMAGE_SIZE).run(policy)
    assert len(fed) >= 3
    assert torch.equal(fed[0]["prev_img"][:, 0], fed[0]["img"])  # before the start: itself
    for before, now in zip(fed, fed[1:], strict=False):
        assert torch.equal(now["prev_img"][:, 0], before["img"])  # what the camera showed then


def test_the_uap_file_round_trips_and_refuses_another_camera_shape(tmp_path: Path):
    g = torch.Generator().manual_seed(0)
    delta = (torch.rand(SHAPE, generator=g) * 2 - 1) * EPS
    path = uap_file(tmp_path / "uap.pt", delta)
    uap = load_uap(path, SHAPE)
    assert torch.equal(uap.delta, delta)
    assert (uap.norm, uap.eps, uap.surrogate["checkpoint"]) == ("linf", EPS, "surrogate.ckpt")
    assert uap.achieved == pytest.approx(float(delta.abs().max()))
    with pytest.raises(ValueError, match=r"uap.pt holds a perturbation of shape \(6, 3, 36, 64\)"):
        load_uap(path, (6, 3, 72, 128))
    with pytest.raises(ValueError, match="exceeds its budget"):
        load_uap(uap_file(tmp_path / "big.pt", 2 * delta.sign() * EPS))
    torch.save({"delta": delta}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a UAP file"):
        load_uap(tmp_path / "other.pt")


def test_the_reference_policies_are_never_attacked():
    spec = PolicySpec("cv", "cv", attack=parse_attack("corruption:snow"))
    with pytest.raises(ValueError, match="attacks apply to model policies only"):
        spec.build()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_tiny_checkpoint(tmp_path_factory.mktemp("tiny"), SMALL_IMAGE_SIZE)


def run_rows(tiny, tmp_path: Path, workers: int, routes: str, *attacks: str) -> dict:
    ckpt, config = tiny
    args = ["closed-loop", "--ckpt", str(ckpt), "--config", str(config), "--names", "tiny"]
    args += ["--routes", routes, "--no-progress", "--attack", *attacks]
    return main([*args, "--workers", str(workers), "--out", str(tmp_path / str(workers))])


def test_attacked_rows_are_the_same_json_in_one_and_in_two_workers(tiny, tmp_path: Path):
    uap = random_uap(tmp_path / "uap_linf.pt")
    attacks = (f"uap:{uap}", "pgd_linf:steps=1")
    one = run_rows(tiny, tmp_path, 1, "10010075", *attacks)
    run_rows(tiny, tmp_path, 2, "10010075", *attacks)
    text = (tmp_path / "1" / "results.json").read_text()
    assert text == (tmp_path / "2" / "results.json").read_text()
    assert list(one["rows"]) == ["tiny + UAP linf 8/255", "tiny + PGD-linf 8/255"]
    policies = json.loads(text)["meta"]["policies"]
    assert policies["tiny + UAP linf 8/255"]["attack"]["sha256"] == uap_sha(uap)
    assert policies["tiny + PGD-linf 8/255"]["attack"]["steps"] == 1
    table = (tmp_path / "1" / "table.md").read_text()
    assert "| tiny + UAP linf 8/255 |" in table
    assert "- tiny + PGD-linf 8/255: white box: PGD-linf 8/255 on this model" in table
    assert (tmp_path / "1" / "rows" / "tiny_UAP_linf_8_255.json").is_file()


@pytest.mark.slow
def test_every_attack_and_the_reference_rows_repeat_over_the_smoke_routes(tiny, tmp_path: Path):
    uap = random_uap(tmp_path / "uap_linf.pt")
    attacks = ("clean", f"uap:{uap}", "pgd_l2:steps=2", "corruption:gaussian_noise:5")
    args = ["closed-loop", "--ckpt", str(tiny[0]), "--config", str(tiny[1]), "--policy", "cv"]
    args += ["--routes", "smoke", "--no-progress", "--attack", *attacks]
    one = main([*args, "--workers", "2", "--out", str(tmp_path / "a")])
    main([*args, "--workers", "2", "--out", str(tmp_path / "b")])
    text = (tmp_path / "a" / "results.json").read_text()
    assert text == (tmp_path / "b" / "results.json").read_text()
    assert json.loads(text)["meta"]["policies"]["cv"]["attack"] is None
    assert list(one["rows"])[0] == "cv" and len(one["rows"]) == 5
    assert "- cv: reference row, never attacked" in (tmp_path / "a" / "table.md").read_text()


def uap_sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize(
    ("attack", "message"),
    [
        ("fgsm", "--attack fgsm: unknown attack 'fgsm'; give clean, uap:FILE"),
        ("uap:", "--attack uap:: give the UAP file"),
        ("uap:missing.pt", "--attack uap:missing.pt: UAP file missing.pt does not exist"),
        ("uap:WRONG", "holds a perturbation of shape (6, 3, 72, 128), but the cameras give"),
        ("pgd_linf:eps=0", "--attack pgd_linf:eps=0: eps must be a number > 0"),
        ("pgd_l2:steps=two", "--attack pgd_l2:steps=two: steps must be an integer >= 1"),
        ("pgd_linf:k=3", "--attack pgd_linf:k=3: unknown option 'k=3'; PGD takes eps=EPS"),
        ("corruption:fog", "--attack corruption:fog: unknown corruption 'fog'; known: contrast"),
        ("corruption:snow:9", "--attack corruption:snow:9: the severity must be 1-5"),
        ("clean:1", "--attack clean:1: clean takes no options"),
    ],
)
def test_bad_attack_values_are_one_line_naming_the_option(
    tiny, tmp_path: Path, capsys, monkeypatch, attack, message
):
    ckpt, config = tiny
    monkeypatch.chdir(tmp_path)
    random_uap(tmp_path / "WRONG", (6, 3, 72, 128))
    args = ["closed-loop", "--ckpt", str(ckpt), "--config", str(config), "--out", "x"]
    with pytest.raises(SystemExit) as stop:
        console_main([*args, "--attack", attack])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_an_attack_without_a_checkpoint_is_refused(tmp_path: Path, capsys):
    args = ["closed-loop", "--policy", "cv", "--attack", "clean", "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as stop:
        console_main(args)
    assert stop.value.code == 2
    assert "--attack applies to checkpoints (--ckpt)" in capsys.readouterr().err


def test_parsed_specs_resolve_their_budgets():
    spec = parse_attack("pgd_l2:eps=1.5:steps=4", seed=2).resolve(SHAPE)
    assert spec == CameraAttackSpec("pgd_l2:eps=1.5:steps=4", "pgd", norm="l2", eps=1.5, steps=4,
                                    seed=2)  # fmt: skip
    default = parse_attack("pgd_linf").resolve(SHAPE)
    assert (default.eps, default.steps) == (EPS, 10)
    assert parse_attack("corruption:frost").severity == 3


def test_row_labels_write_whole_linf_levels_as_fractions_of_255():
    assert parse_attack("pgd_linf:eps=4/255").resolve(SHAPE).label == "+ PGD-linf 4/255"
    assert parse_attack("pgd_l2:eps=1").resolve(SHAPE).label == "+ PGD-l2 1"
    assert parse_attack("pgd_l2").resolve(SHAPE).label == "+ PGD-l2 1.84"
    assert parse_attack("corruption:snow:5").label == "+ snow 5"
