"""Safety rules between the policy and the autopilot that the offline trainer also applies.

The separation rule (a mission setting, ``safety.separation_rule``): a move that would bring
a UAV within ``min_separation`` of another UAV's predicted position is replaced by the safe
move best aligned with it, or by stay when no move is safe. It matters most for UAVs that
converge on the source, where the ones that arrived first hold.
"""

from __future__ import annotations

import numpy as np

from companion.actions import DIRECTIONS, STAY


def separation_filter(
    positions: np.ndarray,
    actions: np.ndarray,
    speed: float,
    horizon_s: float,
    min_separation: float,
    active: np.ndarray,
) -> np.ndarray:
    """Actions (n,) with unsafe moves replaced; positions (n, 3) ENU, active (n,) bool.

    Other UAVs are predicted to fly their intended action for ``horizon_s`` seconds; a
    candidate move is unsafe when its end point is closer than ``min_separation`` to any
    other active UAV's predicted end point and closer than that UAV is now (moves that
    open a gap are always allowed, so two UAVs that start too close can separate).
    """
    positions = np.asarray(positions, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.int64)
    n = positions.shape[0]
    if n < 2:
        return actions
    step = DIRECTIONS * speed * horizon_s  # (27, 3)
    predicted = positions + step[actions]  # (n, 3)
    candidates = positions[:, None, :] + step[None, :, :]  # (n, 27, 3)
    gap_after = np.linalg.norm(candidates[:, :, None, :] - predicted[None, None, :, :], axis=-1)
    gap_now = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)  # (n, n)
    others = active[None, :] & ~np.eye(n, dtype=bool)  # (n, n)
    unsafe_pair = (gap_after < min_separation) & (gap_after < gap_now[:, None, :])
    unsafe = np.any(unsafe_pair & others[:, None, :], axis=2)  # (n, 27)
    unsafe[:, STAY] = False
    chosen_unsafe = unsafe[np.arange(n), actions]
    if not chosen_unsafe.any():
        return actions
    alignment = DIRECTIONS @ DIRECTIONS.T  # (27, 27)
    score = np.where(unsafe, -np.inf, alignment[actions])
    score[:, STAY] = np.where(unsafe[:, STAY], -np.inf, 0.0)
    replacement = np.argmax(score, axis=1)
    return np.where(chosen_unsafe & active, replacement, actions)
