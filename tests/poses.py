"""Hand-made rigid transforms for tests."""

from __future__ import annotations

import numpy as np


def turn_z(deg: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(4,4) turn about z by ``deg`` degrees (counter-clockwise seen from +z), then translation ``t`` (metres)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T
