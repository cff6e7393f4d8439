"""Two companions' ``SwarmLink``s on loopback UDP: positions and shared gas detections.

Each link listens on its own port and sends to the other's, as two companions of a swarm
on a mesh radio would. What one shares, the other must give back (aged to now); a
detection older than ``detection_stale_s`` is left out; garbage and malformed GAS_HIT
datagrams are counted in ``errors`` and the link keeps receiving.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from telemetryhelpers import FLYING

from companion.core.likelihood_arrival import LikelihoodArrival
from companion.core.perception import peer_arrived
from companion.core.search_policies import SearchInputs
from companion.core.step import perception_config
from companion.onboard.search import LiveSearch, arrival_level, live_detection_level
from companion.onboard.swarm_link import SwarmLink
from missions import load_mission
from sim_vehicle.mavlink import free_base
from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import DEBUG_ARRAY_LENGTH, DETECTION_ARRAY_ID
from swarm_common.plume import make_plume

FRAME = GeodeticFrame(lat=36.3725, lon=127.3620, alt=60.0)
RATE_HZ = 20.0
WAIT_S = 5.0


@pytest.fixture()
def pair() -> Iterator[tuple[SwarmLink, SwarmLink, int]]:
    """Links of systems 1 and 2, each the other's peer; and 2's listening port."""
    base = free_base(1, 2)
    one = SwarmLink(
        f"udpin:127.0.0.1:{base}", [f"udpout:127.0.0.1:{base + 1}"], FRAME, 1, rate_hz=RATE_HZ
    )
    two = SwarmLink(
        f"udpin:127.0.0.1:{base + 1}",
        [f"udpout:127.0.0.1:{base}"],
        FRAME,
        2,
        rate_hz=RATE_HZ,
        detection_stale_s=30.0,
    )
    yield one, two, base + 1
    one.close()
    two.close()


def eventually(what: str, done: Callable[[], bool]) -> None:
    end = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < end, f"{what}: not within {WAIT_S} s"
        time.sleep(0.01)


def test_each_gets_the_others_latest_detection_aged_to_now(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: system 1 at a known place, its detection made 5 s ago; system 2 has none.
    one, two, _ = pair
    made = time.monotonic() - 5.0
    hit = (np.array([12.0, -8.0, 10.5]), 0.8, made)
    one.attach(lambda: (np.array([1.0, 2.0, 10.0]), np.array([0.5, 0.0, 0.0])))
    one.share_detections(lambda: hit)
    two.share_detections(lambda: None)

    # Execute: wait until 2 hears 1, then 1 changes its latest detection.
    eventually("2 hears 1's detection", lambda: bool(two.detections()))
    first = two.detections()
    positions, _ = two.neighbours()
    hit = (np.array([20.0, 0.0, 9.0]), 2.5, time.monotonic())
    eventually("2 hears the newer one", lambda: two.detections()[0].level == 2.5)
    later = two.detections()

    # Assert: who, where (exact to float32), how strong, and its age now: the age sent
    # plus the time since (5 s and a little, never less); the newer one replaces it.
    assert [d.system_id for d in first] == [1]
    np.testing.assert_array_equal(first[0].position_enu, [12.0, -8.0, 10.5])
    assert first[0].level == pytest.approx(0.8, rel=1e-6)
    assert 5.0 <= first[0].age_s < 5.0 + WAIT_S
    np.testing.assert_allclose(positions, [[1.0, 2.0, 10.0]], atol=0.02)
    assert len(later) == 1
    np.testing.assert_array_equal(later[0].position_enu, [20.0, 0.0, 9.0])
    assert 0.0 <= later[0].age_s < 1.0
    assert one.detections() == []
    assert one.errors == {} and two.errors == {}


def test_a_detection_older_than_detection_stale_s_is_dropped(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: 2 keeps detections 30 s; system 1's is fresh.
    one, two, _ = pair
    one.share_detections(lambda: (np.array([1.0, 1.0, 5.0]), 1.0, time.monotonic()))
    eventually("2 hears 1's detection", lambda: bool(two.detections()))

    # Execute: ask as of 31 s from now; then 1's detection is 40 s old when sent.
    in_31_s = two.detections(now=time.monotonic() + 31.0)
    old = time.monotonic() - 40.0
    one.share_detections(lambda: (np.array([1.0, 1.0, 5.0]), 1.0, old))
    eventually("2 hears the old one", lambda: two.detections() == [])

    # Assert: stale either way, by its age now, not by when it arrived.
    assert in_31_s == []
    assert two.detections(now=time.monotonic()) == []


def test_garbage_and_malformed_detections_are_counted_and_receiving_goes_on(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: a stranger (system 9) on 2's port; 1 shares nothing yet.
    one, two, port = pair
    stranger = mavlink.MAVLink(None, srcSystem=9, srcComponent=191)
    nan_tail = [math.nan] * (DEBUG_ARRAY_LENGTH - 5)
    malformed = [
        stranger.debug_float_array_encode(0, b"GAS_HIT", DETECTION_ARRAY_ID, [math.nan] * 58),
        stranger.debug_float_array_encode(
            0, b"GAS_HIT", DETECTION_ARRAY_ID, [1.0, 2.0, 3.0, 1.0, -4.0, *nan_tail]
        ),
    ]
    datagrams = [
        b"\x00\xff garbage that is no MAVLink" * 4,
        b"\xfd\x09\x00\x00\x00\x09\xbf\x5e\x01\x00" + b"\x00" * 11,  # a frame with a bad CRC
        *[m.pack(stranger) for m in malformed],
    ]

    # Execute: the datagrams, then a good detection from 1.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for data in datagrams:
            sock.sendto(data, ("127.0.0.1", port))
    eventually(
        "2 counts both malformed GAS_HITs",
        lambda: two.errors["detection_position"] + two.errors["detection_age"] == 2,
    )
    one.share_detections(lambda: (np.array([3.0, 4.0, 5.0]), 1.0, time.monotonic()))
    eventually("2 still hears 1", lambda: [d.system_id for d in two.detections()] == [1])

    # Assert: each refusal under its reason, garbage as bad data, nothing raised.
    errors = two.errors
    assert errors["detection_position"] == 1 and errors["detection_age"] == 1
    assert errors["bad_data"] >= 1
    assert all(thread.is_alive() for thread in two._threads)


def test_a_peers_arrival_heard_over_the_link_is_where_the_swarms_test_looks(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: system 2's search (wind_plume with the swarm's test at 0.9 of the level) and
    # system 1 sharing, first, a detection below the arrival level.
    one, two, _ = pair
    mission = load_mission("wind_plume", {"episode.peer_arrival_fraction": 0.9})
    arrival = arrival_level(mission)
    cfg = perception_config(mission, arrival, live_detection_level(mission, arrival))
    search = LiveSearch(cfg, two, lambda wall: time.monotonic() - wall, 10.0)
    held = np.array([-20.0, 0.0, 12.0])
    shared = [(held, 0.5 * arrival, time.monotonic())]
    one.share_detections(lambda: shared[0])
    near = held + np.array([0.0, 1.5, 0.0])
    beside = np.full((1, cfg.n_sensors), 0.93 * arrival)  # below the level, above 0.9 of it

    # Execute and assert: a detection below the level is no arrival to look around; once
    # system 1 shares one at the level, system 2 beside it declares, and far away does not.
    eventually("2 hears 1's detection", lambda: bool(two.detections()))
    assert search.peer_arrivals().shape == (0, 3)
    shared[0] = (held, 1.2 * arrival, time.monotonic())
    eventually("2 hears 1's arrival", lambda: search.peer_arrivals().shape == (1, 3))
    np.testing.assert_allclose(search.peer_arrivals()[0], held, atol=1e-4)
    assert peer_arrived(beside, near[None, :], search.peer_arrivals(), cfg)[0]
    far = held + np.array([0.0, 6.0, 0.0])
    assert not peer_arrived(beside, far[None, :], search.peer_arrivals(), cfg)[0]


def test_every_reading_of_a_peer_is_taken_once_though_each_is_sent_many_times(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: system 1 shares its latest 8 readings at 20 Hz and takes 50 in its search
    # 77, 10 ms apart, so each goes out in several messages; then it starts search 78.
    one, two, _ = pair
    lock = threading.Lock()
    state: dict[str, Any] = {"epoch": 77, "rows": []}

    def latest() -> tuple[int, list[tuple[int, np.ndarray, float, float]]] | None:
        with lock:
            return (state["epoch"], list(state["rows"][-8:])) if state["rows"] else None

    one.share_readings(latest)
    for seq in range(50):
        with lock:
            state["rows"].append(
                (seq, np.array([seq, -seq, 10.0]), 0.1 * (seq % 4), time.monotonic())
            )
        time.sleep(0.01)
    eventually("2 takes 1's 50 readings", lambda: two.readings_received >= 50)
    time.sleep(0.3)  # more copies of the last ones go out meanwhile
    first = two.new_readings()
    with lock:
        state.update(epoch=78, rows=[(0, np.array([5.0, 5.0, 9.0]), 0.7, time.monotonic())])
    eventually("2 takes the new search's first", lambda: two.readings_received == 51)
    second = two.new_readings()

    # Assert: each of the 50 exactly once, in order, where and how strong it was; the new
    # search's seq 0 is a new reading, not a copy of the old search's.
    assert [r.system_id for r in first] == [1] * 50
    np.testing.assert_array_equal([r.position_enu[0] for r in first], np.arange(50.0))
    np.testing.assert_allclose(
        [r.level for r in first], [0.1 * (k % 4) for k in range(50)], rtol=1e-6
    )
    assert all(r.age_s >= 0.0 for r in first)
    assert len(second) == 1 and second[0].level == pytest.approx(0.7)
    assert one.new_readings() == [] and one.readings_received == 0
    assert two.summary()["readings_received"] == 51 and two.errors == {}


def test_the_pooled_likelihood_test_weighs_the_readings_its_peer_sent(
    pair: tuple[SwarmLink, SwarmLink, int],
) -> None:
    # Prepare: two companions' searches in the intermittent plume with the likelihood test
    # on the swarm's readings (the bundled default) and no belief state: they still send
    # and take in readings (GAS_READ), for the test alone. They circle the source on
    # either side, 4 m apart across the wind.
    one, two, _ = pair
    mission = load_mission("intermittent_plume")
    assert mission.episode.arrival_likelihood_readings == "swarm"
    arrival = arrival_level(mission)
    cfg = perception_config(mission, arrival, live_detection_level(mission, arrival))
    since = lambda wall: time.monotonic() - wall  # noqa: E731
    searches = [
        LiveSearch(cfg, link, since, 10.0, None, LikelihoodArrival(mission, arrival))
        for link in (one, two)
    ]
    offline = LikelihoodArrival(mission, arrival)
    offline.reset(2)
    source = np.array([0.0, 0.0, mission.world.sources[0].height])
    plume = make_plume(mission.world.plume, source[None, :], np.ones(1))
    rng = np.random.default_rng(5)
    wind = np.array([*mission.world.plume.wind, 0.0])
    angles = np.linspace(0.0, 2 * np.pi, 20)
    circle = np.column_stack([np.cos(angles), 2.0 + np.sin(angles), -np.ones(20)])

    # Execute: each step UAV 1 takes its reading, UAV 2 waits for it over the link, then
    # takes its own; the offline test takes both.
    masses = []
    for t in range(20):
        here = source + np.stack([circle[t], circle[t] * [1.0, -1.0, 1.0]])
        gas = np.stack([plume.sample(h + cfg.sensor_offsets, rng) for h in here])
        for i, search in enumerate(searches):
            if i == 1:
                eventually(f"2 hears 1's reading {t}", lambda t=t: two.readings_received > t)
            tel = replace(FLYING, pos_enu=here[i], wind=wind, wind_wall=time.monotonic())
            search.take_in(gas[i : i + 1], tel, float(t))
        offline.update(SearchInputs(gas, here, np.tile(wind, (2, 1)), float(t), np.ones(2, bool)))
        live_test = searches[1].likelihood
        assert live_test is not None
        masses.append(
            (
                live_test.mass_near(0, here[1], wind[:2], cfg.n_sensors),
                offline.mass_near(1, here[1], wind[:2], cfg.n_sensors),
            )
        )

    # Assert: UAV 2 took in all 20 of UAV 1's readings, and its test weighed what the
    # offline test weighs for it (positions and levels cross the link in float32).
    assert searches[1].peer_readings_used == 20
    assert searches[1].summary()["peer_readings_used"] == 20
    np.testing.assert_allclose(np.array(masses)[:, 0], np.array(masses)[:, 1], atol=1e-4)
    assert np.array(masses).max() > 0.1  # the test had something to weigh
