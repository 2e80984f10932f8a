"""The scene the scenario catalogue places its actors into, as the world generator hands it over.

One record for what :func:`datamodules.synthetic.scenarios.place` and
:func:`datamodules.synthetic.maneuver_scenarios.place` both work on, so the two share one signature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from datamodules.synthetic.agents import Actor
from datamodules.synthetic.roads import Layout
from datamodules.synthetic.traffic_control import StopControl


@dataclass(frozen=True)
class Placement:
    """``spawner`` adds actors to the scene (a :class:`~datamodules.synthetic.population.Spawner`:
    ``rng``, ``actors``); ``ego`` is its first actor, driving at ``cruise`` m/s on ``layout`` with
    ``controls``."""

    spawner: Any
    layout: Layout
    controls: list[StopControl]
    ego: Actor
    cruise: float
