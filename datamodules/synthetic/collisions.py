"""Overlap of oriented boxes in the ground plane (separating axis test), vectorised.

The one collision check of the world: :func:`expert_collisions` runs a scene with its expert ego
and lists every contact (the scenario tests assert there is none), and a closed loop scores
infractions with the same overlap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from datamodules.synthetic.world import SIM_HZ

if TYPE_CHECKING:
    from datamodules.synthetic.world import SceneSetup


def box_corners(
    xy: np.ndarray, yaw: np.ndarray, width: np.ndarray, length: np.ndarray
) -> np.ndarray:
    """``[N, 4, 2]`` corners of boxes centred at ``xy [N, 2]`` with heading ``yaw [N]``."""
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = np.stack([c, s], axis=-1) * (length / 2)[:, None]
    left = np.stack([-s, c], axis=-1) * (width / 2)[:, None]
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    return xy[:, None] + signs[None, :, :1] * fwd[:, None] + signs[None, :, 1:] * left[:, None]


def overlaps(box: np.ndarray, others: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Which of ``others [N, 4, 2]`` overlap ``box [4, 2]`` by more than ``margin`` metres
    along every separating axis (margin > 0 ignores grazing contact)."""
    if len(others) == 0:
        return np.zeros(0, dtype=bool)
    a = np.broadcast_to(box, others.shape)
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], others[:, 1:3] - others[:, 0:2]], axis=1)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)  # [N, 4, 2]
    pa = np.einsum("nkd,nad->nka", axes, a)  # [N, 4 axes, 4 corners]
    pb = np.einsum("nkd,nbd->nkb", axes, others)
    depth = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))
    return (depth > margin).all(axis=1)


def expert_collisions(
    setup: SceneSetup, steps: int, margin: float = 0.05
) -> list[tuple[float, str]]:
    """Run ``setup`` for ``steps`` simulation steps; every (time, instance id) at which the
    ego's box overlaps another road user's by more than ``margin`` metres."""
    sim, actors = setup.simulation, setup.actors
    size = np.array([a.size for a in actors])
    hits = []
    for _ in range(steps):
        st = sim.state()
        corners = box_corners(st.xy, st.yaw, size[:, 0], size[:, 1])
        for j in np.flatnonzero(overlaps(corners[0], corners[1:], margin)) + 1:
            hits.append((round(sim.time, 2), actors[j].instance_id))
        sim.step(1.0 / SIM_HZ, st.xy[0])
    return hits
