"""The companion's geofence as pure functions (``companion.core.geofence``), without sockets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.geofence import Geofence, edges, nearest_edge, ray_to_edges, stoppable
from missions import load_mission

DIAMOND = {"area.polygon": [[0.0, -30.0], [30.0, 0.0], [0.0, 30.0], [-30.0, 0.0]]}


def fence(overrides: dict[str, object] | None = None, rate_hz: float = 10.0) -> Geofence:
    return Geofence.from_mission(load_mission("quick", overrides), rate_hz)


@pytest.mark.parametrize(
    ("room", "accel", "latency"), [(0.0, 1.0, 0.2), (3.0, 1.5, 0.2), (40, 3, 0)]
)
def test_the_stoppable_speed_stops_exactly_at_the_wall(
    room: float, accel: float, latency: float
) -> None:
    v = stoppable(room, accel, latency)

    assert v >= 0.0
    assert v * latency + v * v / (2 * accel) == pytest.approx(room, abs=1e-9)


def test_a_velocity_toward_a_wall_is_cut_to_one_that_stops_before_it() -> None:
    f = fence()
    high = f.box[1]
    pos = np.array([high[0] - 3.0, 0.0, 10.0])  # 3 m from the east fence (inside the margin)

    v = f.limit(np.array([5.0, 0.0, 0.0]), pos)

    assert v[0] == pytest.approx(stoppable(3.0, f.braking, f.latency_s))
    # Away from the wall, and along it, nothing changes (below the speed limit).
    np.testing.assert_allclose(f.limit(np.array([-2.0, 1.0, 0.0]), pos), [-2.0, 1.0, 0.0])


def test_the_speed_limit_comes_first() -> None:
    f = fence({"safety.max_speed": 2.0})

    v = f.limit(np.array([3.0, 4.0, 0.0]), np.array([0.0, 0.0, 10.0]))

    assert np.linalg.norm(v) == pytest.approx(2.0)


def test_a_vehicle_outside_is_flown_back_in_whatever_it_was_told() -> None:
    f = fence()
    high = f.box[1]
    east_of = np.array([high[0] + 0.5, 0.0, 10.0])
    above = np.array([0.0, 0.0, high[2] + 2.0])

    assert f.limit(np.array([2.0, 0.0, 0.0]), east_of)[0] == pytest.approx(-0.7)
    assert f.limit(np.zeros(3), above)[2] == pytest.approx(-1.0)


def test_a_thin_altitude_band_keeps_half_of_itself() -> None:
    thin = {"area.altitude": {"min": 5.0, "max": 7.0}, "swarm.start_altitude": 6.0,
            "world.sources": [{"position": None, "height": 6.0}]}  # fmt: skip
    f = fence({**thin, "safety.geofence_margin": 2.0})

    low, high = f.box

    assert (low[2], high[2]) == (5.5, 6.5)


def test_a_polygon_is_fenced_by_its_edges_not_its_box() -> None:
    f = fence(DIAMOND)
    # Toward the north-east edge (x + y = 30) from 10 m inside it, at 45 degrees.
    pos = np.array([10.0, 10.0, 10.0])
    toward = np.array([1.0, 1.0, 0.0]) / math.sqrt(2) * 5.0
    room = (30.0 - 20.0) / math.sqrt(2) - f.mission.safety.geofence_margin

    v = f.limit(toward, pos)

    assert np.linalg.norm(v[:2]) == pytest.approx(stoppable(room, f.braking, f.latency_s))
    # The box alone would have allowed it: the corner (30, 30) of the bounding box is far.
    assert fence().limit(toward, pos)[0] == pytest.approx(toward[0])


def test_outside_a_polygon_only_the_way_back_in_is_flown() -> None:
    f = fence(DIAMOND)
    outside = np.array([20.0, 20.0, 10.0])  # beyond x + y = 30 by 10 / sqrt(2)

    v = f.limit(np.array([1.0, 1.0, 0.0]), outside)

    inward = -np.array([1.0, 1.0]) / math.sqrt(2)
    assert float(v[:2] @ inward) > 0.0
    assert f.excursion(outside[:2]) == pytest.approx(10 / math.sqrt(2))


def test_the_excursion_counts_the_area_not_the_margin_and_the_band_only_in_flight() -> None:
    f = fence()
    e1 = f.mission.area.bounds[0][1]

    assert f.excursion(np.array([e1 - 0.5, 0.0])) == 0.0  # in the margin: not out
    assert f.excursion(np.array([e1 + 1.5, 0.0])) == pytest.approx(1.5)
    top = f.mission.area.altitude.max
    assert f.excursion(np.zeros(2), top + 2.0) == pytest.approx(2.0)
    assert f.excursion(np.zeros(2), None) == 0.0


def test_the_edge_geometry() -> None:
    square = edges(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)))

    d, away = nearest_edge(square, np.array([0.5, -2.0]))
    assert d == pytest.approx(2.0)
    np.testing.assert_allclose(away, [0.0, -1.0])
    assert ray_to_edges(square, np.array([0.5, 0.5]), np.array([1.0, 0.0])) == pytest.approx(0.5)
    assert ray_to_edges(square, np.array([2.0, 2.0]), np.array([1.0, 0.0])) == math.inf
