"""The per-scene expansions a written dataroot carries beside its tables.

``can_bus/<scene>_pose.json``: the ego's CAN bus pose messages (the nuScenes CAN bus expansion's
layout); ``synthetic/<scene>.json``: the scenario labels only the synthetic world knows (what
decides each sample's next 3 s, the lights' states, the next stop line, the ego's lead, the lit
brake lamps).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from datamodules.nuscenes_reader import (
    SYNTHETIC_EXPANSION_VERSION,
    can_bus_file,
    synthetic_file,
)
from datamodules.rotations import yaw_quaternion
from datamodules.synthetic.scene_types import SampleScenario, SceneLog
from datamodules.synthetic.tokens import token, traffic_light_tokens


def write_can_bus(dataroot: Path, sc: SceneLog) -> None:
    """``can_bus/<scene>_pose.json`` in the expansion's layout (quaternions w, x, y, z)."""
    path = can_bus_file(dataroot, sc.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    messages = [
        {
            "utime": m.utime,
            "pos": list(m.translation),
            "orientation": list(yaw_quaternion(m.yaw)),
            "vel": list(m.velocity),
            "accel": list(m.acceleration),
            "rotation_rate": list(m.rotation_rate),
        }
        for m in sc.can_bus
    ]
    path.write_text(json.dumps(messages, indent=0))


def write_synthetic_expansion(dataroot: Path, sc: SceneLog) -> None:
    """``synthetic/<scene>.json``: the scene's scenarios and, per sample, what decides its next
    3 s (ability, cause tags), the lights' states by ``traffic_light`` token, the next stop line
    on the ego's route with what it demands, the ego's lead (instance, free gap and speed along
    the ego's path) and the instances whose brake lamps are lit."""
    lights = {stop.token: traffic_light_tokens(sc.location, stop) for stop in sc.map.stop_lines}
    samples = []
    for i, frame in enumerate(sc.frames):
        info = frame.scenario or SampleScenario()
        states = {
            t: colour.upper()
            for approach, colour in info.light_states.items()
            for t in lights[approach]
        }
        samples.append(
            {
                "sample_token": token("sample", sc.name, i),
                "ability": info.ability,
                "tags": list(info.tags),
                "light_states": states,
                "stop_line": None
                if info.stop_line is None
                else np.round(info.stop_line, 3).tolist(),
                "stop_rule": info.stop_rule,
                "lead": None
                if info.lead is None
                else {
                    "instance_token": token("instance", sc.name, info.lead[0]),
                    "gap": round(info.lead[1], 3),
                    "speed": round(info.lead[2], 3),
                },
                "brake_lights": [
                    token("instance", sc.name, a.instance_id)
                    for a in frame.agents
                    if a.brake_lights
                ],
            }
        )
    doc = {
        "version": SYNTHETIC_EXPANSION_VERSION,
        "scene_token": token("scene", sc.name),
        "scene_name": sc.name,
        "scenarios": list(sc.scenarios),
        "samples": samples,
    }
    path = synthetic_file(dataroot, sc.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
