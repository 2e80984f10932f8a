"""The surfaces of the boxes the cameras see: body colours, windows, wheels, lamps and signs.

A paint function gives the albedo of ray hits on a box (box frame, z from its bottom) and which
of them glow: brake lamps of vehicles, the lit lamp of a signal head; the colours of an instance
follow from its class and id, so it looks the same in every frame.
"""

from __future__ import annotations

import zlib

import numpy as np

from datamodules.synthetic.ground import WHITE
from datamodules.synthetic.scene_types import AgentState, Prop

# class -> candidate body colours (one is picked per instance, then jittered)
PALETTES: dict[str, list[tuple[int, int, int]]] = {
    "vehicle.car": [
        (180, 30, 30),
        (30, 60, 160),
        (220, 220, 220),
        (150, 155, 160),
        (35, 35, 40),
        (40, 110, 70),
        (200, 170, 40),
    ],
    "vehicle.truck": [(230, 120, 30), (240, 240, 235), (60, 90, 140)],
    "vehicle.bus.rigid": [(240, 200, 30), (200, 50, 40)],
    "vehicle.bus.bendy": [(240, 200, 30), (200, 50, 40)],
    "vehicle.trailer": [(205, 205, 200), (120, 120, 125)],
    "vehicle.construction": [(250, 170, 20)],
    "human.pedestrian.adult": [
        (200, 60, 60),
        (60, 130, 200),
        (230, 200, 80),
        (90, 160, 90),
        (240, 240, 240),
        (120, 70, 150),
    ],
    "vehicle.motorcycle": [(20, 20, 20), (170, 20, 30)],
    "vehicle.bicycle": [(20, 170, 180), (230, 90, 160)],
    "movable_object.trafficcone": [(255, 110, 10)],
    "movable_object.barrier": [(215, 35, 35)],
}
DEFAULT_PALETTE = [(200, 0, 200)]
# lamps are emissive: their colour does not depend on the sun (lit) or is a dim glass (unlit)
LAMP_LIT: dict[str, tuple[int, int, int]] = {
    "red": (255, 40, 30),
    "yellow": (255, 200, 20),
    "green": (40, 255, 110),
    "brake": (255, 35, 30),
}
LAMP_UNLIT: dict[str, tuple[int, int, int]] = {
    "red": (70, 22, 22),
    "yellow": (70, 58, 18),
    "green": (18, 60, 30),
    "brake": (115, 25, 25),
}
# signal head face: lamp -> (z range as a share of the head's height), |y| within 0.4 width
SIGNAL_LAMPS: dict[str, tuple[float, float]] = {
    "red": (0.68, 0.95),
    "yellow": (0.37, 0.63),
    "green": (0.05, 0.32),
}
BRAKE_LAMP_Z = (0.3, 0.6)  # share of the vehicle's height
NO_BRAKE_LAMPS = ("vehicle.bicycle", "vehicle.trailer")
WINDOWED = (
    "vehicle.car",
    "vehicle.bus.rigid",
    "vehicle.bus.bendy",
    "vehicle.truck",
    "vehicle.construction",
)


def body_colour(agent: AgentState) -> np.ndarray:
    """The instance's body colour: its class palette, picked and shaded by its id."""
    rng = np.random.default_rng(zlib.crc32(agent.instance_id.encode()))
    palette = PALETTES.get(agent.category, DEFAULT_PALETTE)
    body = np.array(palette[int(rng.integers(len(palette)))], dtype=np.float32)
    return np.clip(body * rng.uniform(0.85, 1.1), 0, 255)


def _box_colours(
    agent: AgentState, body: np.ndarray, local: np.ndarray, axis: np.ndarray
) -> np.ndarray:
    """Albedo of hit points ``local`` (box frame, z from the ground) on faces ``axis``."""
    w, length, h = agent.size
    z = local[:, 2] / h
    out = np.broadcast_to(body, (len(local), 3)).copy()
    side = axis != 2
    dark = np.array([30, 32, 38], dtype=np.float32)
    if agent.category in WINDOWED:
        lo, hi = (0.45, 0.85) if "bus" in agent.category else (0.58, 0.88)
        window = side & (z > lo) & (z < hi)
        if agent.category in ("vehicle.truck", "vehicle.construction"):
            window &= local[:, 0] > length * 0.25  # cab at the front only
        out[window] = (60, 75, 95)
        out[side & (z < 0.16)] = dark  # wheels and shadowed sill
    elif agent.category.startswith("human"):
        out[z > 0.86] = (225, 180, 150)  # head
        out[z < 0.48] = (40, 45, 70)  # legs
    elif agent.category == "movable_object.trafficcone":
        out[(z > 0.55) & (z < 0.72)] = WHITE
    elif agent.category == "movable_object.barrier":
        stripe = np.floor((local[:, 0] + length / 2) / 0.5) % 2 == 0
        out[stripe & side] = WHITE
    elif agent.category in ("vehicle.bicycle", "vehicle.motorcycle"):
        out[z > 0.62] = (50, 60, 120)  # rider
        out[z < 0.35] = dark
    return out


def agent_paint(agent: AgentState, body: np.ndarray):
    """The agent's surface: body, windows and wheels, and its brake lamps on the rear face."""

    def paint(local: np.ndarray, axis: np.ndarray, normal: np.ndarray):
        albedo = _box_colours(agent, body, local, axis)
        emissive = np.zeros(len(local), dtype=bool)
        if agent.category.startswith("vehicle") and agent.category not in NO_BRAKE_LAMPS:
            w, _, h = agent.size
            z = local[:, 2] / h
            y = np.abs(local[:, 1]) / w
            lamp = (normal[:, 0] < -0.5) & (z > BRAKE_LAMP_Z[0]) & (z < BRAKE_LAMP_Z[1])
            lamp &= y > 0.18
            key = "brake"
            if agent.brake_lights:
                albedo[lamp], emissive = LAMP_LIT[key], lamp
            else:
                albedo[lamp] = LAMP_UNLIT[key]
        return albedo, emissive

    return paint


def prop_paint(prop: Prop):
    """A pole, a signal head with its lit lamp, or a stop sign; faces look along +x."""

    def paint(local: np.ndarray, axis: np.ndarray, normal: np.ndarray):
        w, _, h = prop.size
        z = local[:, 2] / h
        y = np.abs(local[:, 1]) / w
        face = normal[:, 0] > 0.5
        emissive = np.zeros(len(local), dtype=bool)
        if prop.kind == "signal_head":
            albedo = np.broadcast_to(np.float32([28, 28, 30]), (len(local), 3)).copy()
            for colour, (lo, hi) in SIGNAL_LAMPS.items():
                lamp = face & (z > lo) & (z < hi) & (y < 0.4)
                lit = colour == prop.state
                albedo[lamp] = LAMP_LIT[colour] if lit else LAMP_UNLIT[colour]
                if lit:
                    emissive |= lamp
            return albedo, emissive
        if prop.kind == "stop_sign":
            albedo = np.broadcast_to(np.float32([150, 150, 155]), (len(local), 3)).copy()
            albedo[face] = (205, 25, 30)
            albedo[face & (z > 0.4) & (z < 0.6) & (y < 0.38)] = WHITE
            return albedo, emissive
        return np.broadcast_to(np.float32([95, 97, 102]), (len(local), 3)).copy(), emissive

    return paint
