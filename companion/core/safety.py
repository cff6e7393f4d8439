"""Safety rules between the policy and the autopilot that the offline trainer also applies.

Both are mission settings, on by default (the paper has neither; ``NO_SAFETY`` turns both
off):

- the separation rule (``safety.separation_rule``): a move whose path over one decision
  would bring a UAV within ``min_separation`` of another UAV's path is replaced. It matters
  most for UAVs that converge on the source, where the ones that arrived first hold.
- the obstacle rule (``safety.obstacle_rule``): a move whose predicted path would come within
  ``uav_radius + obstacle_margin`` (horizontally) of the nearest ranged object's surface
  point is replaced.

A replaced move becomes the safe move best aligned with it. When no safe move goes any way
toward it (an obstacle head-on), a safe move at right angles to it, to the left first, so
that the UAV slides along the obstacle instead of waiting in front of it; stay only when no
such move is safe.
"""

from __future__ import annotations

import numpy as np

from companion.core.actions import DIRECTIONS, STAY


def separation_filter(
    positions: np.ndarray,
    actions: np.ndarray,
    speed: float,
    horizon_s: float,
    min_separation: float,
    active: np.ndarray,
    velocities: np.ndarray | None = None,
    max_accel: float | None = None,
    *,
    movable: np.ndarray | None = None,
    passes: int = 2,
) -> np.ndarray:
    """Actions (n,) with unsafe moves replaced; positions (n, 3) ENU, active (n,) bool.

    Other UAVs are predicted to fly their intended action for ``horizon_s`` seconds, at its
    speed from now on (what a neighbour's reported velocity says, in flight); a candidate
    move is unsafe when it comes closer than ``min_separation`` to any other active UAV
    and closer than that UAV is now (moves that open a gap are always allowed, so two UAVs
    that start too close can separate). With ``velocities`` (n, 3) and ``max_accel`` a
    UAV's own candidate moves are flown as the point mass flies them from its velocity
    (:func:`predicted_paths`) and the gap is the closest along both paths at the same
    times: its momentum counts, and so do paths that cross between their end points.
    Without them, only the straight moves' end points are compared. A second pass (of
    ``passes``) checks the moves against the others' replacements, so that two UAVs that
    both give way do not give way into each other. Only ``movable`` (n,) rows are replaced
    (default: all): a live companion's neighbours keep the moves they report, which their
    own rule already chose (replacing them in its first pass, replacements it cannot see,
    let two real SITLs come within 0.95 m of each other).
    """
    positions = np.asarray(positions, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.int64)
    n = positions.shape[0]
    if n < 2:
        return actions
    if velocities is None or max_accel is None:
        times = np.ones(1)
        paths = (DIRECTIONS * speed * horizon_s)[None, :, None, :].repeat(n, axis=0)
    else:
        paths = predicted_paths(
            np.asarray(velocities, dtype=np.float64), speed, horizon_s, max_accel
        )
        times = np.arange(1, paths.shape[2] + 1) / paths.shape[2]
    candidates = positions[:, None, None, :] + paths  # (n, 27, s, 3)
    steady = (DIRECTIONS * speed * horizon_s)[:, None, :] * times[None, :, None]  # (27, s, 3)
    gap_now = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)  # (n, n)
    others = active[None, :] & ~np.eye(n, dtype=bool)  # (n, n)
    movable = np.ones(n, dtype=bool) if movable is None else np.asarray(movable, dtype=bool)
    given = actions
    for _ in range(passes):
        # The others on their moves at the moves' speed: what their velocities say live.
        intended = positions[:, None, :] + steady[actions]  # (n, s, 3)
        gaps = np.linalg.norm(candidates[:, :, None] - intended[None, None], axis=-1)
        closest = gaps.min(axis=-1)  # (n, 27, n): the closest along the paths
        unsafe_pair = (closest < min_separation) & (closest < gap_now[:, None, :])
        unsafe = np.any(unsafe_pair & others[:, None, :], axis=2)  # (n, 27)
        actions = _replace_unsafe(actions, unsafe & (active & movable)[:, None])
    return np.where(movable, actions, given)


def obstacle_filter(
    actions: np.ndarray,
    velocities: np.ndarray,
    nearest_offset: np.ndarray,
    nearest_clearance: np.ndarray,
    speed: float,
    horizon_s: float,
    max_accel: float,
    keep_clear: float,
) -> np.ndarray:
    """Actions (n,) with moves toward the nearest ranged object replaced.

    The object is taken as its nearest surface point (``nearest_offset`` from the UAV). Each
    candidate move is flown ahead as the point mass would fly it from its current velocity
    (``velocities`` (n, 3), acceleration-limited), so momentum toward the object counts; a
    move is unsafe when that path comes within ``keep_clear`` of the point horizontally
    (towers cannot be overflown) and closer to it than the UAV is now.
    """
    actions = np.asarray(actions, dtype=np.int64)
    near = np.isfinite(nearest_clearance)
    if not near.any():
        return actions
    path = predicted_paths(np.asarray(velocities), speed, horizon_s, max_accel)  # (n,27,s,3)
    offset_h = np.where(near[:, None], np.asarray(nearest_offset)[:, :2], 0.0)  # (n, 2)
    gaps = np.linalg.norm(offset_h[:, None, None, :] - path[..., :2], axis=-1)  # (n, 27, s)
    closest = gaps.min(axis=2)
    gap_now = np.linalg.norm(offset_h, axis=-1)[:, None]
    unsafe = (closest < keep_clear) & (closest < gap_now) & near[:, None]
    return _replace_unsafe(actions, unsafe)


def clear_column(
    position: np.ndarray, neighbours: np.ndarray, min_separation: float, speed: float
) -> np.ndarray:
    """(3,) a horizontal velocity at ``speed`` away from every neighbour (m, 3) closer than
    ``min_separation`` horizontally, above or below included (the landing column): the
    closest pushes the most, one exactly above sends east; zeros when the column is clear."""
    if neighbours.shape[0] == 0:
        return np.zeros(3)
    offsets = position[None, :2] - neighbours[:, :2]
    dist = np.linalg.norm(offsets, axis=1)
    close = dist < min_separation
    if not close.any():
        return np.zeros(3)
    unit = np.where(
        dist[close, None] > 1e-6,
        offsets[close] / np.maximum(dist[close, None], 1e-6),
        np.array([1.0, 0.0]),
    )
    away = (unit * (min_separation - dist[close, None])).sum(axis=0)
    norm = float(np.linalg.norm(away))
    if norm < 1e-9:
        away, norm = np.array([1.0, 0.0]), 1.0
    return np.array([*(away / norm * speed), 0.0])


def predicted_paths(
    velocities: np.ndarray, speed: float, horizon_s: float, max_accel: float, samples: int = 4
) -> np.ndarray:
    """Displacements (n, 27, samples, 3) of every action over the next ``horizon_s``.

    Velocity moves toward the action's setpoint at ``max_accel`` and then holds it, as the
    simulator's point mass (and, roughly, a multicopter's velocity controller) does.
    """
    v0 = velocities[:, None, :]  # (n, 1, 3)
    target = (DIRECTIONS * speed)[None, :, :]  # (1, 27, 3)
    dv = target - v0
    dv_norm = np.linalg.norm(dv, axis=-1, keepdims=True)  # (n, 27, 1)
    t_reach = dv_norm / max_accel
    accel = np.divide(dv, dv_norm, out=np.zeros_like(dv), where=dv_norm > 0) * max_accel
    t = (np.arange(1, samples + 1) / samples * horizon_s)[None, None, :, None]  # (1,1,s,1)
    tr = t_reach[:, :, None, :]
    ramp = np.minimum(t, tr)
    return (
        v0[:, :, None, :] * ramp
        + 0.5 * accel[:, :, None, :] * ramp**2
        + target[:, :, None, :] * np.maximum(t - tr, 0.0)
    )


def _replace_unsafe(actions: np.ndarray, unsafe: np.ndarray) -> np.ndarray:
    """Each unsafe chosen action -> the safe action best aligned with it (or stay)."""
    n = actions.shape[0]
    unsafe = unsafe.copy()
    unsafe[:, STAY] = False
    chosen_unsafe = unsafe[np.arange(n), actions]
    if not chosen_unsafe.any():
        return actions
    alignment = DIRECTIONS @ DIRECTIONS.T  # (27, 27)
    score = np.where(unsafe, -np.inf, alignment[actions])
    score[:, STAY] = 0.0
    replacement = np.argmax(score, axis=1)
    # Blocked head-on: no safe move goes any way toward the wanted one, the best left are at
    # right angles to it, tied with stay at 0, and stay (index 0) won the tie. With the same
    # readings the next step (no sensor noise) the UAV then waited in front of the tower
    # for good: every UAV that failed on unseen maps at noise 0 did. It slides instead:
    # the safe right-angle move to the left of the wanted one, else another horizontal
    # one, else a vertical one; stay only when none is safe.
    stuck = chosen_unsafe & (score.max(axis=1) <= _TIE)
    if stuck.any():
        wanted = DIRECTIONS[actions[stuck]]  # (m, 3)
        horizontal = np.linalg.norm(DIRECTIONS[:, :2], axis=1)  # (27,)
        turn = wanted[:, :1] * DIRECTIONS[None, :, 1] - wanted[:, 1:2] * DIRECTIONS[None, :, 0]
        at_right_angles = np.abs(score[stuck]) <= _TIE
        at_right_angles[:, STAY] = False
        preference = np.where(at_right_angles, 1.0 + horizontal + 0.5 * (turn > _TIE), 0.0)
        best = np.argmax(preference, axis=1)
        replacement[stuck] = np.where(preference.max(axis=1) > 0.0, best, STAY)
    return np.where(chosen_unsafe, replacement, actions)


_TIE = 1e-9
"""Alignments within this of each other are a tie (distinct ones differ by > 0.05)."""
