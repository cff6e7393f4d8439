"""The 27 movement actions of the paper's Fig. 4: stay, and 26 directions of a cube.

Action 0 is ``stay``; actions 1..26 are the unit vectors towards the 6 faces, 12 edges and 8
corners of a cube around the UAV (ENU frame), in ``itertools.product`` order.
"""

from __future__ import annotations

import itertools

import numpy as np

STAY = 0
"""Index of the stay action."""

_CUBE = np.array(
    [d for d in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(d)], dtype=np.float64
)
DIRECTIONS: np.ndarray = np.vstack(
    [np.zeros((1, 3)), _CUBE / np.linalg.norm(_CUBE, axis=1, keepdims=True)]
)
"""(27, 3) unit direction (east, north, up) of every action; row 0 (stay) is zero."""

N_ACTIONS = DIRECTIONS.shape[0]


def velocity_setpoints(actions: np.ndarray, speed: float) -> np.ndarray:
    """ENU velocity setpoints (n, 3) in m/s for actions (n,) at the commanded speed."""
    idx = np.asarray(actions, dtype=np.int64)
    if idx.ndim != 1 or np.any((idx < 0) | (idx >= N_ACTIONS)):
        raise ValueError(f"actions must be a 1-D array of indices in [0, {N_ACTIONS})")
    return DIRECTIONS[idx] * speed


def best_direction(directions_enu: np.ndarray) -> np.ndarray:
    """The move action (1..26) best aligned with each unit vector of (n, 3)."""
    scores = np.asarray(directions_enu) @ DIRECTIONS[1:].T
    return np.argmax(scores, axis=1) + 1
