"""Policies that drive the closed loop: the world's expert, two reference planners and models.

A policy gets an :class:`~ma2t_pl.closed_loop.sensing.Observation` at every keyframe (2 Hz)
and returns a plan: ``PLAN_STEPS`` = 6 waypoints ``[6, 2]`` in the current lidar frame (x
right, y forward), 0.5 s apart, the first 0.5 s ahead, as the models' ``plan_traj``. Declare
``needs_images`` to get the cameras in the batch and ``history`` for the previous keyframes.

* :class:`ExpertPolicy`: the world's own ego driver given the true state: the world's next 3 s
  simulated on a copy, the ego driven by its IDM and stop rules; its positions are the plan.
  The reference that must score a driving score of at least 95.
* :class:`ConstantVelocityPolicy`: the ego's current speed and yaw rate (its CAN status)
  extrapolated along an arc.
* :class:`BlindPolicy`: the blind planner of :mod:`ma2t_pl.baselines` (an MLP on the ego status
  and the command), fitted as ``ma2t baselines`` fits it, or loaded.
* :class:`ModelPolicy`: an :class:`~ma2t_pl.injection.EndToEndModel` (a checkpoint), its
  ``plan_traj``; temporal models get the run's own previous keyframes; optionally under a
  camera attack (:mod:`~ma2t_pl.closed_loop.attacks`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from datamodules.spec import PLAN_DT, PLAN_STEPS
from ma2t_pl.closed_loop.frames import world_to_lidar

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.attacks import CameraAttack
    from ma2t_pl.closed_loop.sensing import Observation
    from ma2t_pl.closed_loop.simulator import ClosedLoop

EXPERT_DT = 0.1  # s: the expert's look-ahead steps the world at its own 10 Hz


class Policy:
    """The interface: ``plan(observation) -> [6, 2]`` lidar-frame waypoints."""

    name = "policy"
    needs_images = False
    history = 0

    def start(self, loop: ClosedLoop) -> None:
        """Called once at the start of each route (reset any per-route state here)."""

    def plan(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError


class ExpertPolicy(Policy):
    """The world's expert: its IDM and stop rules on a copy of the true world, 3 s ahead."""

    name = "expert"

    def plan(self, obs: Observation) -> np.ndarray:
        from datamodules.synthetic.world import EGO_REAR_AXLE
        from ma2t_pl.closed_loop.route_setup import fork
        from ma2t_pl.closed_loop.sensing import LIDAR_AHEAD

        sim = fork(obs.loop.sim)
        sim.ego_pose = None  # the copy's ego drives by its own IDM, from its current s and speed
        every = round(PLAN_DT / EXPERT_DT)
        points = []
        for step in range(1, PLAN_STEPS * every + 1):
            st = sim.state()
            sim.step(EXPERT_DT, st.xy[0])
            if step % every == 0:
                st = sim.state()
                yaw = float(st.yaw[0])
                lidar = st.xy[0] + (LIDAR_AHEAD - EGO_REAR_AXLE) * np.array(
                    [math.cos(yaw), math.sin(yaw)]
                )
                points.append(lidar)
        return world_to_lidar(np.stack(points), obs.lidar_pose)


def arc_plan(speed: float, yaw_rate: float, lidar_ahead: float) -> np.ndarray:
    """The lidar origin's positions over the plan's horizon for a rear axle on an arc of
    constant ``speed`` and ``yaw_rate``, in the current lidar frame."""
    t = np.arange(1, PLAN_STEPS + 1) * PLAN_DT
    yaw = yaw_rate * t
    if abs(yaw_rate) < 1e-6:
        x, y = speed * t, np.zeros_like(t)
    else:
        r = speed / yaw_rate
        x, y = r * np.sin(yaw), r * (1 - np.cos(yaw))
    # rear axle (ego frame, x forward, y left) -> lidar origin -> relative to the lidar now
    ex = x + lidar_ahead * np.cos(yaw) - lidar_ahead
    ey = y + lidar_ahead * np.sin(yaw)
    return np.stack([-ey, ex], axis=-1)


class ConstantVelocityPolicy(Policy):
    """The ego's current speed and yaw rate, from its CAN status, held for 3 s."""

    name = "cv"

    def plan(self, obs: Observation) -> np.ndarray:
        from ma2t_pl.closed_loop.sensing import LIDAR_AHEAD

        status = obs.batch["ego_status"][0]
        return arc_plan(float(status[0]), float(status[3]), LIDAR_AHEAD)


class BlindPolicy(Policy):
    """The blind planner (ego status + command MLP) of :mod:`ma2t_pl.baselines`."""

    name = "blind"

    def __init__(self, planner: Any) -> None:
        self.planner = planner.eval()

    def plan(self, obs: Observation) -> np.ndarray:
        import torch

        data = {
            "ego_status": torch.from_numpy(obs.batch["ego_status"]),
            "command": torch.from_numpy(obs.batch["command"]),
        }
        return self.planner.plan(data)[0].double().numpy()


def save_blind_planner(planner: Any, path: Path, steps: int) -> None:
    """Write a fitted :class:`~ma2t_pl.baselines.BlindPlanner` (weights and input scaling)."""
    import torch

    torch.save(
        {
            "state_dict": planner.state_dict(),
            "status_mean": planner.status_mean,
            "status_std": planner.status_std,
            "status_dim": int(planner.status_mean.shape[0]),
            "prior": bool(planner.prior),
            "steps": int(steps),
        },
        path,
    )


def load_blind_planner(path: Path) -> Any:
    """The planner :func:`save_blind_planner` wrote (read with ``weights_only=True``)."""
    import torch

    from ma2t_pl.baselines import BlindPlanner

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"blind planner {path} does not exist")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        planner = BlindPlanner(int(saved["status_dim"]), prior=bool(saved.get("prior", False)))
        planner.load_state_dict(saved["state_dict"])
    except (KeyError, RuntimeError, TypeError, ValueError) as err:
        raise ValueError(
            f"{path} is not a blind planner saved by ma2t closed-loop ({err})"
        ) from err
    planner.status_mean, planner.status_std = saved["status_mean"], saved["status_std"]
    return planner.eval()


def fit_blind_planner(train_batches: Any, seed: int = 0) -> tuple[Any, int]:
    """The blind planner fitted as ``ma2t baselines`` fits each of its seeds: the training
    length picked on held-out training scenes, then trained on the whole training split."""
    from ma2t_pl.baselines import PLAN_KEYS, gather, select_blind_steps
    from ma2t_pl.baselines import fit_blind_planner as fit

    train = gather(train_batches, PLAN_KEYS + ("scene_index",))
    steps = select_blind_steps(train, seed)
    planner, _ = fit(train, steps, seed)
    return planner.eval(), steps


def model_history(model: Any) -> int:
    """How many previous keyframes a model reads (0 for a single-frame model)."""
    history_bev = getattr(model, "history_bev", None)
    return int(getattr(history_bev, "frames", 0) or 0)


class ModelPolicy(Policy):
    """A trained end-to-end model: the batch in, ``outputs["plan_traj"][0]`` out.

    With an ``attack`` (:mod:`~ma2t_pl.closed_loop.attacks`) the model sees the attacked camera
    images at every keyframe, and a temporal model the attacked images of its previous keyframes
    (what its cameras showed then), not the clean ones the loop keeps.
    """

    needs_images = True

    def __init__(self, model: Any, name: str = "model", attack: CameraAttack | None = None) -> None:
        self.model = model.eval()
        self.name = name
        self.history = model_history(model)
        self.attack = attack
        self._seen: dict[int, Any] = {}  # keyframe -> the attacked images [1, N, 3, H, W]

    def start(self, loop: ClosedLoop) -> None:
        self._seen = {}

    def plan(self, obs: Observation) -> np.ndarray:
        import torch

        batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in obs.batch.items()}
        if self.attack is not None:
            batch = self._attacked(batch, obs)
        with torch.no_grad():
            out = self.model(batch)
        return out.outputs["plan_traj"][0].double().cpu().numpy()

    def _attacked(self, batch: dict[str, Any], obs: Observation) -> dict[str, Any]:
        assert self.attack is not None
        k = obs.keyframe
        if self.history:
            batch["prev_img"] = self._previous(batch["prev_img"], k, None)
        img = self.attack(self.model, batch, obs)
        obs.attacked_img = img.numpy()
        if self.history:
            self._seen[k] = img
            batch["prev_img"] = self._previous(batch["prev_img"], k, img)
            self._seen = {j: v for j, v in self._seen.items() if j == 0 or j >= k - self.history}
        return {**batch, "img": img}

    def _previous(self, prev: Any, keyframe: int, current: Any) -> Any:
        """``prev_img`` from the attacked images of the previous keyframes, nearest first; before
        the run's start the first keyframe repeats (``prev_valid`` False), as the loop does. At
        keyframe 0 that is this keyframe, known only once attacked (``current``)."""
        import torch

        frames = []
        for step in range(1, self.history + 1):
            j = max(keyframe - step, 0)
            if j < keyframe:
                frames.append(self._seen[j][0])
            else:
                frames.append(current[0] if current is not None else prev[0, step - 1])
        return torch.stack(frames)[None]
