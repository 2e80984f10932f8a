"""Overlap of oriented boxes in the ground plane (separating axis test), vectorised.

The one collision check of the world: the scenario tests assert with it that the expert ego
never touches another road user, and a closed loop scores infractions with it.
"""

from __future__ import annotations

import numpy as np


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
