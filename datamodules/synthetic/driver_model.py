"""How every simulated driver accelerates: the Intelligent Driver Model behind an obstacle, and
a planned stop at a stop line that demands one.

The IDM (Treiber, Hennecke, Helbing 2000) follows a lead or stops behind a standing obstacle;
its braking starts far away and grows smoothly, so a driver's acceleration tells how near the
obstacle is. A stop line is braked for differently, as drivers do: speed kept until stopping
needs ``LINE_BRAKE``, then that constant deceleration (:func:`stop_line_limits`), so the ego
status does not tell a light or a sign ahead. One place, so that planners written against this
world (``studies/ego_predictability.py``) drive by the very same rules.
"""

from __future__ import annotations

import numpy as np

# Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) of every vehicle, the ego included
IDM_MAX_ACCEL = 1.6  # m/s^2
IDM_COMFORT_BRAKE = 2.5  # m/s^2
IDM_MIN_GAP = 2.0  # m
IDM_HEADWAY = 1.3  # s
MAX_BRAKE = 8.0  # m/s^2
# a stop line is not followed like a lead: a driver keeps its speed until the stop needs
# LINE_BRAKE, then brakes at that constant deceleration to stand LINE_MARGIN before the line,
# so the ego's speed and acceleration do not tell a light or a sign ahead, the cameras do
LINE_BRAKE = 2.0  # m/s^2
LINE_MARGIN = 1.0  # m
LINE_HOLD = 0.5  # m of room left within which a slow vehicle stands
LINE_HOLD_SPEED = 0.5  # m/s


def idm_desired_gap(speed: np.ndarray, lead_speed: np.ndarray) -> np.ndarray:
    """The IDM's desired gap ``s*`` (m) behind an obstacle moving at ``lead_speed``."""
    v = speed
    return (
        IDM_MIN_GAP
        + v * IDM_HEADWAY
        + v * (v - lead_speed) / (2 * np.sqrt(IDM_MAX_ACCEL * IDM_COMFORT_BRAKE))
    )


def idm_acceleration(
    speed: np.ndarray, desired_speed: np.ndarray, gap: np.ndarray, lead_speed: np.ndarray
) -> np.ndarray:
    """The IDM's acceleration towards ``desired_speed`` behind an obstacle ``gap`` metres ahead
    moving at ``lead_speed`` (``gap`` inf: a free road)."""
    v = speed
    s_star = idm_desired_gap(v, lead_speed)
    interaction = np.where(
        np.isfinite(gap), (np.maximum(s_star, IDM_MIN_GAP) / np.maximum(gap, 0.1)) ** 2, 0
    )
    acc = IDM_MAX_ACCEL * (1 - (v / desired_speed) ** 4 - interaction)
    return np.clip(acc, -MAX_BRAKE, IDM_MAX_ACCEL)


def stop_line_limits(
    speed: np.ndarray, gap: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per vehicle with a line ``gap`` metres ahead that demands a stop (inf: none): the speed
    it may still approach at (``LINE_BRAKE`` stops it in the room left) and the acceleration
    the line imposes (inf while the braking point is ahead; the constant deceleration that
    stops it there once reached; standing at the line)."""
    room = gap - LINE_MARGIN
    line = np.isfinite(gap)
    cap = np.where(line, np.sqrt(2 * LINE_BRAKE * np.maximum(room, 0.0)), np.inf)
    need = speed**2 / (2 * np.maximum(room, 1e-3))
    accel = np.where(line & (need >= LINE_BRAKE), -np.minimum(need, MAX_BRAKE), np.inf)
    at_line = line & (room < LINE_HOLD) & (speed < LINE_HOLD_SPEED)  # no creeping over it
    accel = np.where(at_line, np.maximum(-speed / dt, -MAX_BRAKE), accel)
    return cap, accel
