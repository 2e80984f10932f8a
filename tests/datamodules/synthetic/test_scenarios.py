"""The scenario world: its expert never collides and obeys every light and sign, the lamps show
on the pixels, and the nuScenes format carries the lights, stop lines and labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datamodules.rotations import yaw_matrix
from datamodules.scene_files import synthetic_file
from datamodules.spec import ABILITIES, DEFAULT_IMAGE_SIZE, STOP_RULE_NAMES
from datamodules.synthetic.agents import Simulation
from datamodules.synthetic.collisions import expert_collisions
from datamodules.synthetic.driver_model import LINE_BRAKE, LINE_HOLD, LINE_MARGIN
from datamodules.synthetic.ground import GroundTexture
from datamodules.synthetic.recording import generate_scene
from datamodules.synthetic.render import DEFAULT_LIGHTING, Renderer
from datamodules.synthetic.scenarios import CAMERA_TAGS, CATALOGUE
from datamodules.synthetic.scene_types import AgentState, Frame, Prop
from datamodules.synthetic.traffic_control import GREEN, RED, STOP_SIGN, YELLOW, SignalPlan
from datamodules.synthetic.world import SIM_HZ, build_scene
from tests.untouched import untouched

# 23 s, longer than a default scene: the expert meets its first lights and drives on from them
STEPS = 230


def _rule_breaks(sim: Simulation, steps: int) -> tuple[list[str], int]:
    """Every line the ego crosses on red or at an unserved stop sign, and how many times it
    stood at a red light and then drove on at green."""
    rules = sim.rules
    mine = np.flatnonzero(rules.actor == 0)
    breaks, waited_then_went = [], 0
    stood_at_red = set()
    for _ in range(steps):
        gap_before = rules.s_line[mine] - sim.s[0] - sim.front[0]
        for k, r in enumerate(mine):
            control = rules.controls[rules.control[r]]
            state = control.state(sim.time)
            if 0 < gap_before[k] < 5.0 and sim.v[0] < 0.1 and state == RED:
                stood_at_red.add(r)
        served = rules.served[mine].copy()
        time = sim.time
        sim.step(1.0 / SIM_HZ, sim.state().xy[0])
        gap_after = rules.s_line[mine] - sim.s[0] - sim.front[0]
        for k in np.flatnonzero((gap_before >= 0) & (gap_after < 0)):
            r = mine[k]
            control = rules.controls[rules.control[r]]
            if control.kind == STOP_SIGN:
                if not served[k]:
                    breaks.append(f"{control.token}: stop sign not served at t={time:.1f}")
            elif control.state(time) == RED:
                breaks.append(f"{control.token}: crossed on red at t={time:.1f}")
            elif r in stood_at_red and control.state(time) == GREEN:
                waited_then_went += 1
    return breaks, waited_then_went


def _check_scenes(seed: int, count: int) -> None:
    collisions, breaks, went = {}, {}, 0
    for index in range(count):
        hits = expert_collisions(build_scene(seed, index), STEPS)
        if hits:
            collisions[index] = hits[:3]
        broken, n = _rule_breaks(build_scene(seed, index).simulation, STEPS)
        if broken:
            breaks[index] = broken
        went += n
    assert not collisions, f"the expert ego collided: {collisions}"
    assert not breaks, f"the expert ego broke a traffic rule: {breaks}"
    assert went > 0, "no scene had the ego wait at a red light and go on green"


def test_expert_never_collides_and_obeys_every_light_and_sign() -> None:
    _check_scenes(seed=11, count=10)


@pytest.mark.slow
def test_expert_never_collides_over_200_scenes() -> None:
    _check_scenes(seed=1, count=200)


def test_a_driver_brakes_for_a_stop_line_late_and_at_a_constant_deceleration() -> None:
    # scene 3 of seed 0: the ego cruises towards a light that turns red on its approach
    sim = build_scene(0, 3).simulation
    dt = 1.0 / SIM_HZ
    coasting, braking = [], []
    for _ in range(200):
        gap, v = sim.ego_line_gap(), float(sim.v[0])
        if np.isfinite(gap) and v < 0.05:
            break  # standing at the line
        sim.step(dt, sim.state().xy[0])
        if not np.isfinite(gap) or v < 1.0:
            continue
        need = v**2 / (2 * (gap - LINE_MARGIN))
        (braking if need >= LINE_BRAKE else coasting).append((need, float(sim.accel[0])))
    assert len(coasting) > 10 and len(braking) > 10
    # before its braking point the line does not slow it (the IDM would from 80 m away)
    assert min(a for _, a in coasting) > -0.5
    for need, accel in braking:  # then the constant deceleration that stops it at the line
        assert need < 1.25 * LINE_BRAKE
        assert accel == pytest.approx(-need, abs=0.3)
    assert sim.v[0] < 0.05
    assert LINE_MARGIN - 0.1 < gap < LINE_MARGIN + LINE_HOLD


def test_a_stop_sign_waits_for_a_slow_priority_vehicle_that_can_speed_up() -> None:
    # scene 65 of seed 1: a crossroad car crawls (0.6 m/s, 22 m out) as the ego stands at its
    # stop sign, then speeds up; at its crawl it looks far in time, at full acceleration not
    setup = build_scene(1, 65)
    sim = setup.simulation
    car = next(i for i, a in enumerate(setup.actors) if a.instance_id.endswith("/024"))
    dt = 1.0 / SIM_HZ
    crossed_at = None
    for step in range(120):
        st = sim.state()
        yaw = st.yaw[0]
        rel = st.xy[car] - st.xy[0]
        lateral = -rel[0] * np.sin(yaw) + rel[1] * np.cos(yaw)  # left of the ego's heading
        if crossed_at is None and lateral < -3.0:
            crossed_at = step * dt
        if crossed_at is None and step * dt > 5.0:
            assert sim.v[0] < 0.1, f"the ego left its stop sign at {step * dt:.1f} s, car coming"
        sim.step(dt, st.xy[0])
    assert crossed_at is not None  # the car went by before the ego went
    assert not expert_collisions(build_scene(1, 65), steps=120)


def test_a_left_turn_judged_before_a_red_light_is_judged_again_after_it() -> None:
    # scene 117 of seed 1: the gap in the oncoming stream is judged (open) 80 m out; then the
    # red light holds both the ego and the oncoming car 070, which go together on green
    setup = build_scene(1, 117)
    sim = setup.simulation
    car = next(i for i, a in enumerate(setup.actors) if a.instance_id.endswith("/070"))
    gate = sim.gates[0]
    dt = 1.0 / SIM_HZ
    opened_early, stood, car_passed_first = False, False, False
    for _ in range(230):
        opened_early |= gate.open and sim.v[0] > 5.0
        stood |= sim.v[0] < 0.1
        if stood and not car_passed_first and sim.v[car] > 3.0:
            car_passed_first = sim.v[0] < 0.1  # the car is on its way while the ego waits
        sim.step(dt, sim.state().xy[0])
    assert opened_early and stood and car_passed_first
    assert not expert_collisions(build_scene(1, 117), steps=230)


def test_signal_plan_cycles_each_group_green_yellow_red_with_an_all_red_gap() -> None:
    plan = SignalPlan((8.0, 6.0), 0.0)
    states = [(plan.state(0, t), plan.state(1, t)) for t in np.arange(0, plan.cycle, 0.1)]
    assert (GREEN, GREEN) not in states and (YELLOW, GREEN) not in states  # never both go
    assert states[0] == (GREEN, RED) and plan.state(0, 8.5) == YELLOW
    assert plan.state(0, 11.5) == RED and plan.state(1, 11.5) == RED  # all red
    assert plan.state(1, 12.5) == GREEN
    assert plan.next_change(0, 1.0, GREEN) == pytest.approx(plan.cycle, abs=0.06)


def _render_one(frame: Frame) -> np.ndarray:
    texture = GroundTexture(np.full((4, 4, 3), 90, np.float32), -1e3, -1e3, 1e3)
    renderer = Renderer(DEFAULT_IMAGE_SIZE, texture, DEFAULT_LIGHTING)
    return renderer.render(frame)["CAM_FRONT"].astype(np.int64)


@pytest.mark.parametrize("distance", [15.0, 30.0])
def test_the_lit_lamp_of_a_signal_head_shows_on_the_front_camera(distance: float) -> None:
    """At the default resolution the state of a far-side head reads from the pixels."""

    def image(state: str) -> np.ndarray:
        head = Prop("signal_head", (distance, 0.0, 4.6), (1.3, 0.5, 2.2), np.pi, state)
        return _render_one(Frame(0, (0.0, 0.0, 0.0), 0.0, props=[head]))

    red, green, yellow = image(RED), image(GREEN), image(YELLOW)
    redness = lambda img: (img[..., 0] - img[..., 1]).max()  # noqa: E731
    greenness = lambda img: (img[..., 1] - img[..., 0]).max()  # noqa: E731
    assert redness(red) > 100 and greenness(red) < 40
    assert greenness(green) > 100 and redness(green) < 40
    assert not np.array_equal(yellow, red) and not np.array_equal(yellow, green)


def test_brake_lamps_light_up_on_the_rear_of_a_car_ahead() -> None:
    def image(lit: bool) -> np.ndarray:
        car = AgentState("car", "vehicle.car", (1.95, 4.62, 1.73), (14.0, 0.0, 0.87), 0.0, (0, 0))
        car.brake_lights = lit
        return _render_one(Frame(0, (0.0, 0.0, 0.0), 0.0, agents=[car]))

    lit, dark = image(True), image(False)
    assert lit[..., 0].max() >= 230 and dark[..., 0].max() < 200
    assert (np.abs(lit - dark).sum(-1) > 60).sum() >= 4  # several pixels change


def test_a_signal_head_faces_its_approach_only() -> None:
    """The head facing away shows its dark back: the colour is not visible from behind."""
    head = Prop("signal_head", (20.0, 0.0, 4.6), (1.3, 0.5, 2.2), 0.0, RED)
    back = _render_one(Frame(0, (0.0, 0.0, 0.0), 0.0, props=[head]))
    assert (back[..., 0] - back[..., 1]).max() < 40


def test_every_keyframe_is_labelled_and_most_are_decided_by_what_the_cameras_show() -> None:
    frames = [f for i in range(4) for f in generate_scene(3, i).frames]
    labels = [f.scenario for f in frames]
    assert all(s is not None for s in labels)
    assert {s.ability for s in labels} <= {"", *ABILITIES}
    assert {s.stop_rule for s in labels} <= set(STOP_RULE_NAMES)
    decided = np.mean([any(t in CAMERA_TAGS for t in s.tags) for s in labels])
    assert decided > 0.5
    for s in labels:  # a stop rule in force names its line
        assert s.stop_rule == "none" or s.stop_line is not None


def test_the_props_stand_where_the_map_puts_the_lights() -> None:
    scene = generate_scene(3, 0)
    heads = [p for p in scene.frames[0].props if p.kind == "signal_head"]
    poses = [pose for line in scene.map.stop_lines for pose in line.light_poses]
    assert len(heads) == len(poses) > 0
    for head, (x, y, z, yaw) in zip(heads, poses, strict=True):
        assert np.allclose(head.center, (x, y, z)) and head.yaw == pytest.approx(yaw)


def test_the_dataroot_carries_lights_stop_lines_and_per_sample_labels(
    small_dataroot: Path, tmp_path: Path
) -> None:
    map_api = pytest.importorskip("nuscenes.map_expansion.map_api")
    version = small_dataroot / "v1.0-mini"
    scenes = json.loads((version / "scene.json").read_text())
    samples = {s["token"]: s for s in json.loads((version / "sample.json").read_text())}
    for scene in scenes:
        assert "scenarios:" in scene["description"]
        doc = json.loads(synthetic_file(small_dataroot, scene["name"]).read_text())
        assert doc["scene_token"] == scene["token"]
        assert set(doc["scenarios"]) <= set(CATALOGUE)
        tokens = [r["sample_token"] for r in doc["samples"]]
        assert len(tokens) == scene["nbr_samples"] and set(tokens) <= set(samples)
    log = json.loads((version / "log.json").read_text())[0]
    # the devkit opens the four real locations only: the same file under a real name
    maps = tmp_path / "maps" / "expansion"
    maps.mkdir(parents=True)
    src = small_dataroot / "maps" / "expansion" / f"{log['location']}.json"
    (maps / "boston-seaport.json").write_text(src.read_text())
    nmap = map_api.NuScenesMap(dataroot=str(tmp_path), map_name="boston-seaport")
    assert nmap.stop_line, "no stop lines in the map expansion"
    for record in nmap.stop_line:
        assert record["stop_line_type"] in ("TRAFFIC_LIGHT", "STOP_SIGN")
        assert nmap.extract_polygon(record["polygon_token"]).area > 0
        if record["stop_line_type"] == "TRAFFIC_LIGHT":
            assert len(record["cue"]) == 2  # far-side and near-side heads
            assert all(light["items"] and "pose" in light for light in record["cue"])


def test_a_camera_ray_reaches_the_near_head_from_the_stop_line() -> None:
    """From a stop line the ego waits at, some camera still sees the near-side head."""
    scene = generate_scene(3, 0)
    line = next(sl for sl in scene.map.stop_lines if sl.light_poses)
    x, y, z, yaw = line.light_poses[1]
    approach = np.array([np.cos(yaw), np.sin(yaw)])  # the head faces the approach
    ego_xy = line.points.mean(axis=0) + 3.0 * approach
    rel = yaw_matrix(-(yaw + np.pi))[:2, :2] @ (np.array([x, y]) - ego_xy)
    bearing = np.degrees(np.arctan2(rel[1], rel[0]))
    assert -90 < bearing < 0  # ahead right: the front-right camera's field (yaw -55 +- 35 deg)


def test_the_batch_carries_the_labels_in_the_lidar_frame(small_dataroot: Path, tmp_path: Path):
    from datamodules.datamodule import NuScenesDataModule
    from tests.conftest import SMALL_IMAGE_SIZE

    dm = NuScenesDataModule(
        str(small_dataroot), "v1.0-mini", image_size=SMALL_IMAGE_SIZE, batch_size=4,
        num_workers=0, cache_dir=str(tmp_path), val_scenes=1,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    scene = json.loads((small_dataroot / "v1.0-mini" / "scene.json").read_text())[-1]
    doc = json.loads(synthetic_file(small_dataroot, scene["name"]).read_text())
    for k, rec in enumerate(doc["samples"][:4]):
        want = ABILITIES.index(rec["ability"]) if rec["ability"] else -1
        assert int(batch["ability"][k]) == want
        assert int(batch["stop_rule"][k]) == STOP_RULE_NAMES.index(rec["stop_rule"])
        lead = rec["lead"]
        want_lead = [1.0, 0.0, 0.0, 0.0] if lead is None else [1.0, 1.0, lead["gap"], lead["speed"]]
        assert batch["lead"][k].tolist() == pytest.approx(want_lead, abs=1e-5)
        if rec["stop_line"] is None:
            assert (batch["stop_line"][k] == 0).all()
            continue
        # back to the global frame with the sample's own lidar pose
        line = batch["stop_line"][k].double().numpy()
        pts = np.concatenate([line, np.zeros((2, 1)), np.ones((2, 1))], axis=1)
        back = (pts @ batch["lidar2global"][k].double().numpy().T)[:, :2]
        assert np.allclose(back, rec["stop_line"], atol=1e-3)


def test_a_bad_label_file_is_refused_naming_the_file_and_field(small_dataroot: Path, tmp_path):
    from datamodules.errors import DatasetFormatError
    from datamodules.scene_files import load_scenario_labels

    scene = json.loads((small_dataroot / "v1.0-mini" / "scene.json").read_text())[0]
    doc = json.loads(synthetic_file(small_dataroot, scene["name"]).read_text())
    tokens = [r["sample_token"] for r in doc["samples"]]
    doc["samples"][1]["ability"] = "parking"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with untouched(bad), pytest.raises(DatasetFormatError, match=r"bad\.json.*sample 1: ability"):
        load_scenario_labels(bad, tokens)
    del doc["samples"][1]["stop_rule"]
    bad.write_text(json.dumps(doc))
    with untouched(bad), pytest.raises(DatasetFormatError, match="missing field"):
        load_scenario_labels(bad, tokens)
    doc["samples"][1]["stop_rule"] = "none"
    doc["samples"][1]["ability"] = ""
    doc["samples"][2]["lead"] = {"instance_token": "x", "gap": "far", "speed": 3.0}
    bad.write_text(json.dumps(doc))
    with untouched(bad), pytest.raises(DatasetFormatError, match=r"bad\.json.*sample 2: lead"):
        load_scenario_labels(bad, tokens)


def test_ma2t_data_scenarios_counts_every_keyframe_once(small_dataroot: Path, tmp_path, capsys):
    from ma2t_pl.cli import main

    main(
        [
            "data", "scenarios", "--dataroot", str(small_dataroot), "--version", "v1.0-mini",
            "--out", str(tmp_path / "s.json"),
        ]
    )  # fmt: skip
    stats = json.loads((tmp_path / "s.json").read_text())
    records = [
        r
        for f in sorted((small_dataroot / "synthetic").glob("*.json"))
        for r in json.loads(f.read_text())["samples"]
    ]
    assert stats["samples"] == len(records) == sum(stats["abilities"].values())
    assert sum(stats["stop_rules"].values()) == len(records)
    decided = sum(any(t in CAMERA_TAGS for t in r["tags"]) for r in records)
    assert stats["camera_decided"] == decided
    assert "decided by what only the cameras show" in capsys.readouterr().out


def test_ma2t_data_scenarios_refuses_a_dataroot_without_labels(tmp_path: Path) -> None:
    from datamodules.nuscenes_reader import DatasetFormatError
    from datamodules.synthetic.scenario_stats import scenario_stats

    with pytest.raises(DatasetFormatError, match="no synthetic expansion files"):
        scenario_stats(tmp_path)


def test_a_val_stride_keeps_every_kth_sample_of_every_val_scene(small_dataroot: Path, tmp_path):
    from datamodules.datamodule import NuScenesDataModule
    from tests.conftest import SMALL_IMAGE_SIZE

    dm = NuScenesDataModule(
        str(small_dataroot), "v1.0-mini", image_size=SMALL_IMAGE_SIZE, batch_size=4,
        num_workers=0, cache_dir=str(tmp_path), val_scenes=1, val_stride=3,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("validate")
    frames = [(int(b["scene_index"][i]), int(b["frame_index"][i])) for b in dm.val_dataloader()
              for i in range(len(b["frame_index"]))]  # fmt: skip
    assert frames == [(1, 0), (1, 3)]  # the val scene's four samples, every third
    assert dm.val_set.scene_lengths == [2]
    with pytest.raises(ValueError, match="val_stride"):
        NuScenesDataModule(
            str(small_dataroot), "v1.0-mini", val_stride=0, cache_dir=str(tmp_path)
        ).setup()
