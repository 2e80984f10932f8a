"""What the ego senses in the closed loop: the policy's observation at a keyframe.

The six cameras rendered by the data's renderer from the ego's simulated pose (with the scene's
ground texture and lighting, then the data's JPEG encoding), the camera matrices as the reader
builds them, the CAN bus status of the simulated ego, UniAD's command on the route ahead and,
for temporal policies, this run's previous keyframes: a batch of one in ``datamodules/spec.py``'s
layout. :class:`EgoSensors` is the part of :class:`~ma2t_pl.closed_loop.simulator.ClosedLoop`
that makes it.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

from datamodules.nuscenes_reader import pose_matrix
from datamodules.spec import PLAN_DT, PLAN_STEPS
from datamodules.synthetic.nuscenes_writer import JPEG_QUALITY
from datamodules.synthetic.render import Renderer, scene_renderer
from datamodules.synthetic.rig import LIDAR_TRANSLATION
from datamodules.synthetic.scene_types import Frame
from datamodules.synthetic.traffic_control import props_at
from datamodules.synthetic.world import ANNOTATION_RADIUS, agent_state, render_rng
from datamodules.targets import camera_targets, planning_command
from ma2t_pl.closed_loop.frames import Pose, world_to_lidar
from ma2t_pl.closed_loop.vehicle import VehicleState

if TYPE_CHECKING:
    from ma2t_pl.closed_loop.policies import Policy
    from ma2t_pl.closed_loop.simulator import ClosedLoop


LIDAR_AHEAD = LIDAR_TRANSLATION[0]  # m: the lidar origin ahead of the rear axle (0.94)
COMMAND_HORIZON_S = PLAN_STEPS * PLAN_DT  # UniAD's command reads the plan's last point (3 s)


@dataclass
class Observation:
    """What a policy gets at a keyframe.

    ``batch`` is the spec layout with a batch of one (numpy): ``ego_status``, ``command``,
    ``lidar2global`` always; ``img``, ``lidar2img``, ``cam_intrinsic``, ``cam2lidar`` for a
    policy that needs images, and ``prev_*`` for one with a history. ``loop`` is the running
    simulation itself, for privileged policies (the expert) and the white-box attack's reference
    plan only. ``attacked_img`` is what an attacked model saw (the animation shows it).
    """

    time: float
    keyframe: int
    lidar_pose: Pose  # the lidar origin's world x, y and the ego's yaw
    ego: VehicleState
    batch: dict[str, np.ndarray]
    loop: ClosedLoop
    attacked_img: np.ndarray | None = None


def _jpeg_round_trip(img: np.ndarray) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    buf.seek(0)
    with Image.open(buf) as decoded:
        return np.asarray(decoded.convert("RGB"), dtype=np.uint8)


def ego_to_global(rear_axle: VehicleState) -> np.ndarray:
    """The ego pose matrix (rear axle, z = 0), as the data's ``ego_pose``."""
    out = np.eye(4)
    c, s = math.cos(rear_axle.yaw), math.sin(rear_axle.yaw)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = rear_axle.x, rear_axle.y
    return out


class EgoSensors:
    """The ego's sensors, a part of :class:`~ma2t_pl.closed_loop.simulator.ClosedLoop`.

    They read the loop's state: ``route``, ``sim`` (the world), ``ego`` (the vehicle's state),
    ``time``, ``projector`` (the ego's lane), ``image_size``, ``jpeg``, ``_renderer`` (made on
    first use), ``_lidar`` (lidar -> ego), and keep this run's previous keyframes in ``_history``
    (``history_frames`` of them for the policy).
    """

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            setup, spec = self.route.setup, self.route.spec
            # the data's render stream: the same ground texture and lighting as the scene's
            # dataset images
            rng = render_rng(spec.seed, spec.index)
            self._renderer = scene_renderer(setup.map_geometry(), self.image_size, rng)
        return self._renderer

    def lidar_pose(self, state: VehicleState | None = None) -> Pose:
        """The lidar origin's world x, y and the ego's yaw: the frame plans are made in."""
        state = state or self.ego
        c, s = math.cos(state.yaw), math.sin(state.yaw)
        return (state.x + LIDAR_AHEAD * c, state.y + LIDAR_AHEAD * s, state.yaw)

    def frame(self) -> Frame:
        """The current instant as the renderer's :class:`Frame` (the ego's pose, the road users
        within the data's annotation radius, the lights as they show now)."""
        st = self.sim.state()
        lamps = self.sim.brake_lights()
        agents = []
        for i, actor in enumerate(self.route.setup.actors[1:], start=1):
            distance = float(np.linalg.norm(st.xy[i] - st.xy[0]))
            if distance < ANNOTATION_RADIUS:
                agents.append(agent_state(actor, st, i, bool(lamps[i]), distance))
        return Frame(
            timestamp_us=round(self.time * 1e6),
            ego_translation=(self.ego.x, self.ego.y, 0.0),
            ego_yaw=self.ego.yaw,
            agents=agents,
            props=props_at(self.route.setup.controls, self.time),
        )

    def camera_inputs(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The six images (float32 [6, 3, H, W] in [0, 1]) and their camera matrices."""
        images = self.renderer.render(self.frame())
        rig = self.renderer.rig
        pixels = []
        for cam in rig:
            img = images[cam.channel]
            pixels.append(_jpeg_round_trip(img) if self.jpeg else img)
        img = np.stack(pixels).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        ego2global = ego_to_global(self.ego)
        cam2global = np.stack([ego2global @ pose_matrix(c.translation, c.rotation) for c in rig])
        size = np.array([self.image_size] * len(rig), np.float64)
        matrices = camera_targets(
            ego2global @ self._lidar,
            cam2global,
            np.stack([c.intrinsic for c in rig]),
            size,
            self.image_size,
        )
        return img, matrices

    def ego_status(self) -> np.ndarray:
        """The CAN bus status of the simulated ego (``spec.EGO_STATUS_FIELDS``): its speed now,
        its acceleration and yaw rate over the last step, the lateral acceleration
        ``speed x yaw rate``, as the data's CAN bus expansion gives them."""
        e = self.ego
        return np.array([e.speed, e.accel, e.speed * e.yaw_rate, e.yaw_rate], np.float32)

    def command(self) -> int:
        """UniAD's command on the route ahead: its point where the current speed takes the car
        in 3 s, in the lidar frame (x >= 2 m RIGHT, <= -2 m LEFT, else FORWARD)."""
        s, _ = self.projector.project(self.ego.centre())
        ahead = self.route.ego_path.pose(s + self.ego.speed * COMMAND_HORIZON_S)[0]
        point = world_to_lidar(ahead[None], self.lidar_pose())
        return planning_command(point, np.ones(1))

    def observe(self, keyframe: int, policy: Policy) -> Observation:
        ego2global = ego_to_global(self.ego)
        lidar2global = ego2global @ self._lidar
        batch: dict[str, np.ndarray] = {
            "ego_status": self.ego_status()[None],
            "command": np.array([self.command()], np.int64),
            "lidar2global": lidar2global[None].astype(np.float32),
        }
        if policy.needs_images:
            img, matrices = self.camera_inputs()
            batch["img"] = img[None]
            for key, value in matrices.items():
                batch[key] = value[None]
            if policy.history:
                batch.update(self._previous(keyframe, img, matrices["lidar2img"], lidar2global))
        return Observation(self.time, keyframe, self.lidar_pose(), self.ego, batch, self)

    def _previous(
        self, keyframe: int, img: np.ndarray, lidar2img: np.ndarray, lidar2global: np.ndarray
    ) -> dict[str, np.ndarray]:
        """The previous keyframes of this run, nearest first, as the dataset gives them: before
        the first keyframe the first one repeats with ``prev_valid`` False."""
        current = {"img": img, "lidar2img": lidar2img, "lidar2global": lidar2global}
        self._history.append((keyframe, current))
        known = dict(self._history)
        steps = range(1, self.history_frames + 1)
        prev = [known[max(keyframe - s, 0)] for s in steps]
        now = np.linalg.inv(lidar2global)
        first = max(keyframe - self.history_frames, 0)
        self._history = [(k, v) for k, v in self._history if k >= first or k == 0]
        return {
            "prev_img": np.stack([p["img"] for p in prev])[None],
            "prev_lidar2img": np.stack([p["lidar2img"] for p in prev])[None],
            "prev2lidar": np.stack([now @ p["lidar2global"] for p in prev])[None].astype(
                np.float32
            ),
            "prev_valid": np.array([[keyframe - s >= 0 for s in steps]]),
        }
