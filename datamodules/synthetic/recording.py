"""A scene's log: the world run at 10 Hz and recorded as 2 Hz keyframes and a CAN bus.

:func:`generate_scene` steps the scene of :func:`~datamodules.synthetic.world.build_scene` with
its own expert ego and records, per keyframe, the ego pose, the annotated road users, the lights
and signs and the scenario labels of the next 3 s; and the ego's CAN bus messages at the
simulation rate.
"""

from __future__ import annotations

import numpy as np

from datamodules.spec import KEYFRAME_HZ, PLAN_STEPS, SAMPLES_PER_SCENE
from datamodules.synthetic import scenarios
from datamodules.synthetic.agents import ActorState
from datamodules.synthetic.scene_types import CanPose, Frame, SceneLog
from datamodules.synthetic.traffic_control import props_at
from datamodules.synthetic.world import (
    ANNOTATION_RADIUS,
    SIM_HZ,
    agent_state,
    build_scene,
    ego_frame_origin,
)

TIMESTAMP_ORIGIN_US = 1_533_000_000_000_000


def generate_scene(seed: int, index: int, samples_per_scene: int = SAMPLES_PER_SCENE) -> SceneLog:
    """Scene ``index`` of the dataset with ``seed``: roads, traffic, ego route, 2 Hz keyframes."""
    setup = build_scene(seed, index, samples_per_scene)
    name, layout, sim = setup.name, setup.layout, setup.simulation

    steps_per_sample = round(SIM_HZ / KEYFRAME_HZ)
    states, ego_track, lamps, causes, lines, leads = [], [], [], [], [], []
    horizon = PLAN_STEPS * steps_per_sample  # the causes of the next 3 s label a keyframe
    for step in range((samples_per_scene - 1) * steps_per_sample + horizon):
        st = sim.state()
        if step % steps_per_sample == 0 and len(states) < samples_per_scene:
            states.append(st)
            lamps.append(sim.brake_lights())
            lines.append(sim.ego_line())
            gap, lead_speed, blocker = sim.obstacles(st)  # slot 0: the ego's driver
            b = int(blocker[0])
            leads.append(
                None
                if b < 0
                else (setup.actors[b].instance_id, float(gap[0]), float(lead_speed[0]))
            )
        if step < samples_per_scene * steps_per_sample:
            ego_track.append(st)
        sim.step(1.0 / SIM_HZ, st.xy[0])
        causes.append(sim.ego_cause)
        if step + 1 == samples_per_scene * steps_per_sample:
            ego_track.append(sim.state())  # one more for the rates of the last message

    dist = np.stack([np.linalg.norm(st.xy - st.xy[0], axis=1) for st in states])  # [T, N]
    near = dist < ANNOTATION_RADIUS
    frames = []
    t0 = TIMESTAMP_ORIGIN_US + index * 60_000_000
    for t, st in enumerate(states):
        yaw = float(st.yaw[0])
        origin = ego_frame_origin(st)
        agents = []
        for i, actor in enumerate(setup.actors[1:], start=1):
            seen = np.flatnonzero(near[:, i])
            if len(seen) == 0 or not (seen[0] <= t <= seen[-1]):
                continue  # annotated over one contiguous stretch of frames
            agents.append(agent_state(actor, st, i, bool(lamps[t][i]), float(dist[t, i])))
        time = t / KEYFRAME_HZ
        window = causes[t * steps_per_sample : t * steps_per_sample + horizon]
        frames.append(
            Frame(
                timestamp_us=t0 + round(t * 1e6 / KEYFRAME_HZ),
                ego_translation=(float(origin[0]), float(origin[1]), 0.0),
                ego_yaw=yaw,
                agents=agents,
                props=props_at(setup.controls, time),
                scenario=scenarios.sample_scenario(
                    setup.controls, time, window, lines[t], leads[t]
                ),
            )
        )
    geometry = setup.map_geometry()
    turns = sum(p.kind == "junction" and p.turn != 0 for p in layout.pieces)
    description = (
        f"{setup.road_type} road, {setup.lanes} lane(s) per direction, "
        f"{turns} junction turns on the route; scenarios: "
        + (", ".join(setup.scenarios) if setup.scenarios else "none")
    )
    return SceneLog(
        name,
        name,
        description,
        frames,
        geometry,
        can_bus(ego_track, t0),
        setup.scenarios,
    )


def can_bus(track: list[ActorState], t0_us: int) -> list[CanPose]:
    """The ego's CAN bus pose messages at the simulation rate, one per state but the last.

    Speed is the simulated one; acceleration and yaw rate are what the vehicle does over the
    next simulation step (what an IMU reads at that instant; the planning horizon starts 0.5 s
    later), the lateral acceleration ``speed * yaw rate``. Positions are the ego frame's origin,
    as in ``ego_pose``.
    """
    dt = 1.0 / SIM_HZ
    messages = []
    for k, (now, nxt) in enumerate(zip(track[:-1], track[1:], strict=True)):
        yaw, speed = float(now.yaw[0]), float(now.speed[0])
        yaw_rate = float(np.arctan2(np.sin(nxt.yaw[0] - yaw), np.cos(nxt.yaw[0] - yaw))) / dt
        origin = ego_frame_origin(now)
        messages.append(
            CanPose(
                utime=t0_us + round(k * 1e6 * dt),
                translation=(float(origin[0]), float(origin[1]), 0.0),
                yaw=yaw,
                velocity=(speed, 0.0, 0.0),
                acceleration=((float(nxt.speed[0]) - speed) / dt, speed * yaw_rate, 0.0),
                rotation_rate=(0.0, 0.0, yaw_rate),
            )
        )
    return messages
