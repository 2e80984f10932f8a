"""The tokens of the written nuScenes records: md5 hashes of their identifying names.

The tables, the map expansion and the synthetic expansion name the same records by these
tokens, so they link up, and the same scenes give byte-identical files.
"""

from __future__ import annotations

import hashlib

from datamodules.synthetic.scene_types import StopLineGeometry


def token(*parts: object) -> str:
    """Deterministic 32-hex token from a record's identifying names."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def traffic_light_tokens(location: str, stop_line: StopLineGeometry) -> list[str]:
    """The ``traffic_light`` tokens of a signalised stop line's heads, in its order."""
    return [
        token("traffic_light", location, stop_line.token, k)
        for k in range(len(stop_line.light_poses))
    ]
