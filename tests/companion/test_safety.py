"""The separation rule keeps UAVs apart and leaves safe moves alone."""

import numpy as np

from companion.core.actions import DIRECTIONS, STAY, best_direction
from companion.core.safety import obstacle_filter, predicted_paths, separation_filter

EAST = int(best_direction(np.array([[1.0, 0, 0]]))[0])
WEST = int(best_direction(np.array([[-1.0, 0, 0]]))[0])


def test_head_on_moves_are_replaced_and_gap_kept():
    pos = np.array([[0.0, 0, 10], [3.0, 0, 10]])
    out = separation_filter(pos, np.array([EAST, WEST]), 1.0, 1.0, 2.0, np.ones(2, bool))
    after = pos + DIRECTIONS[out]
    assert np.linalg.norm(after[0] - after[1]) >= 2.0 - 1e-9
    assert not np.array_equal(out, [EAST, WEST])


def test_safe_moves_and_crashed_neighbours_are_left_alone():
    pos = np.array([[0.0, 0, 10], [20.0, 0, 10]])
    actions = np.array([EAST, WEST])
    np.testing.assert_array_equal(
        separation_filter(pos, actions, 1.0, 1.0, 2.0, np.ones(2, bool)), actions
    )
    close = np.array([[0.0, 0, 10], [1.5, 0, 10]])
    inactive = np.array([True, False])  # the neighbour crashed: it is not kept clear of
    out = separation_filter(close, np.array([EAST, STAY]), 1.0, 1.0, 2.0, inactive)
    assert out[0] == EAST


def test_moves_that_open_a_gap_are_allowed_when_already_too_close():
    pos = np.array([[0.0, 0, 10], [1.0, 0, 10]])
    out = separation_filter(pos, np.array([WEST, STAY]), 1.0, 1.0, 2.0, np.ones(2, bool))
    assert out[0] == WEST


NORTH = int(best_direction(np.array([[0.0, 1.0, 0]]))[0])


def closest_along(pos, vel, actions, speed, accel):
    """The closest two UAVs come along their predicted paths over one second."""
    paths = predicted_paths(vel, speed, 1.0, accel, samples=20)
    a = pos[0] + paths[0, actions[0]]
    b = pos[1] + paths[1, actions[1]]
    return float(np.linalg.norm(a - b, axis=1).min())


def test_paths_that_cross_between_their_end_points_are_kept_apart():
    # Two UAVs at 4 m/s on crossing courses: their end points a second on are 2.8 m apart,
    # but half-way both are at the crossing.
    pos = np.array([[-2.0, 0, 10], [0.0, -2.0, 10]])
    vel = np.array([[4.0, 0, 0], [0.0, 4.0, 0]])
    actions = np.array([EAST, NORTH])
    assert closest_along(pos, vel, actions, 4.0, 3.0) < 0.5

    ends_only = separation_filter(pos, actions, 4.0, 1.0, 2.0, np.ones(2, bool))
    along = separation_filter(pos, actions, 4.0, 1.0, 2.0, np.ones(2, bool), vel, 3.0)

    np.testing.assert_array_equal(ends_only, actions)  # the end points alone look safe
    assert not np.array_equal(along, actions)
    assert closest_along(pos, vel, along, 4.0, 3.0) > closest_along(pos, vel, actions, 4.0, 3.0)


def test_momentum_toward_a_neighbour_counts():
    # Flying east at 2 m/s towards a hovering UAV 3.2 m ahead: keeping on east's straight
    # end point (2, 0) would look 1.2 m off, and the move given instead keeps 2 m along
    # its path, the drift east while it brakes included.
    pos = np.array([[0.0, 0, 10], [3.2, 0, 10]])
    vel = np.array([[2.0, 0, 0], [0.0, 0, 0]])
    actions = np.array([EAST, STAY])
    out = separation_filter(pos, actions, 2.0, 1.0, 2.0, np.ones(2, bool), vel, 3.0)
    assert out[0] != EAST
    assert closest_along(pos, vel, out, 2.0, 3.0) >= 2.0 - 0.05


def test_obstacle_rule_counts_momentum_toward_a_tower():
    # A UAV 2 m from a tower's surface, flying at it at 2 m/s: a sideways move would still
    # carry it within the keep-clear distance (acceleration-limited), so it is replaced.
    north = int(best_direction(np.array([[0, 1.0, 0]]))[0])
    offset = np.array([[2.0, 0.0, 0.0]])  # nearest surface point 2 m east
    vel = np.array([[2.0, 0.0, 0.0]])
    paths = predicted_paths(vel, 2.0, 1.0, 3.0)[0]
    closest = np.linalg.norm(paths[:, :, :2] - offset[0, :2], axis=2).min(axis=1)
    assert closest[north] < 1.5  # momentum: the sideways move is not safe
    out = obstacle_filter(np.array([north]), vel, offset, np.array([2.0]), 2.0, 1.0, 3.0, 1.5)
    assert out[0] != north
    assert closest[out[0]] >= 1.5 or out[0] == STAY
    # Far from anything, nothing changes.
    far = obstacle_filter(
        np.array([EAST]), vel, np.array([[30.0, 0, 0]]), np.array([30.0]), 2.0, 1.0, 3.0, 1.5
    )
    assert far[0] == EAST


def test_predicted_paths_follow_the_point_mass():
    from companion.core.actions import velocity_setpoints
    from missions import load_mission
    from sim_vehicle import Swarm

    mission = load_mission("quick", {"world.obstacles.count": 0})
    swarm = Swarm(mission, np.random.default_rng(0), n_agents=1)
    swarm.reset()
    swarm.step(velocity_setpoints(np.array([WEST]), 2.0))  # build up a velocity first
    before = swarm.readings()
    swarm.step(velocity_setpoints(np.array([EAST]), 2.0))
    after = swarm.readings()
    predicted = predicted_paths(before.velocities, 2.0, 1.0, mission.safety.max_accel)
    moved = after.positions[0] - before.positions[0]
    np.testing.assert_allclose(predicted[0, EAST, -1, :2], moved[:2], atol=0.15)


def test_a_tower_head_on_is_flown_around_not_waited_in_front_of():
    # A UAV that wants to go east, straight through a tower, with no noise to break the tie:
    # every move with any east in it is blocked near the tower, and stay used to win the
    # tie with the moves at right angles, so the UAV waited there for good (every failure
    # of gradient following on unseen maps at noise 0). Fly the rule step by step with a
    # point mass that follows each move exactly.
    speed, horizon, accel, keep_clear = 2.0, 0.5, 100.0, 1.5
    centre, radius = np.array([10.0, 0.0]), 1.0
    pos = np.array([0.0, 0.0, 10.0])
    vel = np.zeros(3)
    closest = np.inf
    for step in range(60):
        to_axis = centre - pos[:2]
        clearance = float(np.linalg.norm(to_axis)) - radius
        closest = min(closest, clearance)
        offset = np.array([[*(to_axis * clearance / np.linalg.norm(to_axis)), 0.0]])
        action = obstacle_filter(
            np.array([EAST]), vel[None], offset, np.array([clearance]), speed, horizon, accel,
            keep_clear,
        )[0]  # fmt: skip
        if step > 0 and pos[0] > centre[0] + radius + 1.0:
            break
        assert action != STAY, f"stopped at {pos} (step {step})"
        vel = DIRECTIONS[action] * speed
        pos = pos + vel * horizon
    assert pos[0] > centre[0] + radius + 1.0, f"never got past the tower: {pos}"
    assert closest >= keep_clear - 0.35  # it slid along, it did not cut through


def test_a_live_neighbours_reported_move_is_kept_and_given_way_to():
    # Head-on at 2 m/s, 4 m apart: offline both give way; a live companion (row 0) cannot
    # change its neighbour's move (row 1), so it gives way alone, against that move.
    pos = np.array([[0.0, 0, 10], [4.0, 0, 10]])
    vel = np.array([[2.0, 0, 0], [-2.0, 0, 0]])
    actions = np.array([EAST, WEST])
    both = separation_filter(pos, actions, 2.0, 1.0, 2.0, np.ones(2, bool), vel, 3.0)
    live = separation_filter(
        pos, actions, 2.0, 1.0, 2.0, np.ones(2, bool), vel, 3.0, movable=np.array([True, False])
    )

    assert both[0] != EAST and both[1] != WEST
    assert live[1] == WEST and live[0] != EAST
    # Giving way alone cannot keep 2 m at a closing speed of 4 m/s, but it keeps them
    # from touching (1 m, centre to centre), which keeping on would not.
    assert (
        closest_along(pos, vel, live, 2.0, 3.0) > 1.0 > closest_along(pos, vel, actions, 2.0, 3.0)
    )
