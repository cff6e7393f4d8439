"""Real flights with MAVSDK-Python (the 4.x native binding, no mavsdk_server), both flavours.

MAVSDK connects as a real ground station would: PX4 style, the vehicle sends UDP to a port
MAVSDK listens on (``udpin://``); ArduPilot style, MAVSDK is a TCP client of the vehicle
(``tcpout://``). Everything MAVSDK does goes through its own plugins (telemetry, action,
offboard, param); the server runs in this process on a background thread at a speedup, on
free loopback ports picked at random. Vehicle-clock times come from ``MavlinkServer.now``.

ArduCopter streams nothing until asked and MAVSDK does not ask it (it only sets
EXTENDED_SYS_STATE's interval), so, as a MAVSDK user of a real ArduCopter must, the
ArduPilot flights first set the ``MAV1_*`` stream rates through MAVSDK's param plugin.

Two vehicles at once: one MAVSDK instance with one connection per vehicle, since the server
gives each vehicle its own port (MAVSDK 4.x would also take several on one udpin port).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import pymap3d  # type: ignore[import-untyped]  # ships no type hints
import pytest

pytest.importorskip("mavsdk.asyncio", reason="needs MAVSDK-Python 4.x (native binding)")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from missions import load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

SPEEDUP = 5.0
WAIT = 5.0
"""Wall seconds any single step may take."""
TEST_LIMIT = 10.0
"""Wall seconds a whole test may take."""
TAKEOFF_ALT = 3.0
CRUISE = 3.0
"""Vehicle seconds of offboard velocity that are measured."""
STREAMS = {"MAV1_EXT_STAT": 2, "MAV1_POSITION": 10, "MAV1_EXTRA1": 4, "MAV1_EXTRA3": 2}
"""ArduPilot stream rates (Hz) the test sets: SYS_STATUS (health), GLOBAL_POSITION_INT,
ATTITUDE, EXTENDED_SYS_STATE (landed state)."""

T = TypeVar("T")


async def step(what: str, awaitable: Awaitable[T]) -> T:
    """Await one step, failing with its name after WAIT wall seconds."""
    try:
        return await asyncio.wait_for(awaitable, WAIT)
    except asyncio.TimeoutError:
        raise AssertionError(f"{what}: nothing within {WAIT} s") from None


async def _first(stream: AsyncIterator[T], until: Callable[[T], bool]) -> T:
    try:
        async for value in stream:
            if until(value):
                return value
        raise AssertionError("the stream ended")
    finally:
        await stream.aclose()  # type: ignore[attr-defined]


async def first(what: str, stream: AsyncIterator[T], until: Callable[[T], bool]) -> T:
    """The first value of a MAVSDK subscription for which ``until`` holds (WAIT at most)."""
    return await step(what, _first(stream, until))


async def vehicle_seconds(server: MavlinkServer, seconds: float) -> None:
    """Sleep until ``seconds`` of vehicle time have passed."""
    end = server.now + seconds
    while server.now < end:
        await asyncio.sleep(0.01)


def toward_centre(server: MavlinkServer, i: int, speed: float) -> tuple[float, float]:
    """A (north, east) velocity from vehicle i's home toward the centre of the quick
    mission's area (its origin, ±30 m): the clock stops a vehicle at the area's bounding box,
    and homes may lie a few metres from it; toward the centre there are 30 m at least."""
    east, north, _ = server.autopilot(i).home_enu
    distance = math.hypot(east, north)
    assert distance > 1.0
    return -speed * north / distance, -speed * east / distance


def ned_between(a: Any, b: Any) -> tuple[float, float, float]:
    """Metres north, east, down from MAVSDK Position a to Position b."""
    n, e, d = pymap3d.geodetic2ned(
        b.latitude_deg,
        b.longitude_deg,
        b.absolute_altitude_m,
        a.latitude_deg,
        a.longitude_deg,
        a.absolute_altitude_m,
    )
    return float(n), float(e), float(d)


@dataclass
class Drone:
    """One vehicle as MAVSDK sees it, with the plugins the flights use."""

    system: System
    telemetry: TelemetryAsync
    action: ActionAsync
    offboard: OffboardAsync
    param: ParamAsync

    @classmethod
    def of(cls, system: System) -> Drone:
        return cls(
            system,
            TelemetryAsync(system),
            ActionAsync(system),
            OffboardAsync(system),
            ParamAsync(system),
        )


@dataclass
class Flight:
    sysid: int
    start: Any
    """Position (GLOBAL_POSITION_INT) on the ground before arming."""
    cruise_start: Any
    cruise_end: Any
    cruise_seconds: float
    """Vehicle seconds between the two cruise positions."""
    cruise_velocity: Any
    """telemetry.velocity_ned at the end of the cruise."""
    held_velocity: Any
    """telemetry.velocity_ned two vehicle seconds after offboard.stop."""


def mission() -> Any:
    return load_mission("quick")


@contextlib.asynccontextmanager
async def mavsdk_and_server(flavour: str, n: int) -> AsyncIterator[tuple[Mavsdk, MavlinkServer]]:
    """One MAVSDK instance with one connection per vehicle, and the server it talks to."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        if flavour == "px4":
            base = free_base(1, n)
            ports = PortPlan(tcp_base=None, udp_client_base=base, udp_server_base=None)
            urls = [f"udpin://127.0.0.1:{base + i}" for i in range(n)]
        else:
            base = free_base(10, n)
            ports = PortPlan(tcp_base=base, udp_client_base=None, udp_server_base=None)
            urls = [f"tcpout://127.0.0.1:{base + 10 * i}" for i in range(n)]
        server = MavlinkServer(
            mission(),
            n_vehicles=n,
            flavour=flavour,  # type: ignore[arg-type]
            speedup=SPEEDUP,
            ports=ports,
        )
        if flavour == "px4":  # MAVSDK listens first, as for PX4 SITL
            for url in urls:
                await step(f"add {url}", mavsdk.add_any_connection(url))
            server.start()
        else:  # the TCP server must be up before MAVSDK connects
            server.start()
            for url in urls:
                await step(f"add {url}", mavsdk.add_any_connection(url))
        try:
            yield mavsdk, server
        finally:
            server.stop()


async def autopilots(mavsdk: Mavsdk, n: int) -> list[System]:
    """Wait until MAVSDK has discovered n autopilots; sorted by system id."""

    async def poll() -> list[System]:
        while True:
            found = [s for s in await mavsdk.get_systems() if await s.has_autopilot()]
            if len(found) >= n:
                ids = [await s.get_system_id() for s in found]
                return [s for _, s in sorted(zip(ids, found, strict=True), key=lambda p: p[0])]
            await asyncio.sleep(0.02)

    return await step(f"{n} autopilots", poll())


async def fly(
    drone: Drone, server: MavlinkServer, flavour: str, velocity_ne: tuple[float, float]
) -> Flight:
    """Connect, arm, take off, fly a NED velocity in offboard, stop, land, until disarmed."""
    tel, action, offboard = drone.telemetry, drone.action, drone.offboard
    sysid = await drone.system.get_system_id()
    if flavour == "ardupilot":
        assert await step("MAV1_POSITION", drone.param.get_param_int("MAV1_POSITION")) == 0
        for name, hz in STREAMS.items():
            await step(f"set {name}", drone.param.set_param_int(name, hz))
    await first("health_all_ok", tel.subscribe_health_all_ok(), bool)
    start = await first("position", tel.subscribe_position(), lambda p: True)
    await first("on ground", tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND)

    await step("set_takeoff_altitude", action.set_takeoff_altitude(TAKEOFF_ALT))
    await step("arm", action.arm())
    await first("armed", tel.subscribe_armed(), bool)
    await step("takeoff", action.takeoff())
    await first("in air", tel.subscribe_landed_state(), lambda s: s == LandedState.IN_AIR)
    top = await first(
        "at takeoff altitude",
        tel.subscribe_position(),
        lambda p: abs(p.relative_altitude_m - TAKEOFF_ALT) < 0.3,
    )
    # PX4 holds in AUTO.LOITER (HOLD); ArduCopter stays in GUIDED, which MAVSDK reads as OFFBOARD.
    hover = FlightMode.HOLD if flavour == "px4" else FlightMode.OFFBOARD
    await first("hover after takeoff", tel.subscribe_flight_mode(), lambda m: m == hover)

    vn, ve = velocity_ne
    await step("set_velocity_ned", offboard.set_velocity_ned(VelocityNedYaw(vn, ve, 0.0, 0.0)))
    await step("offboard.start", offboard.start())
    await first("offboard", tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
    await first(
        "up to speed",
        tel.subscribe_velocity_ned(),
        lambda v: v.north_m_s * vn + v.east_m_s * ve > 0.98 * (vn**2 + ve**2),
    )
    cruise_from = server.now
    cruise_start = await tel.position()
    await step("cruise", vehicle_seconds(server, CRUISE))
    cruise_end = await tel.position()
    cruise_seconds = server.now - cruise_from
    cruise_velocity = await tel.velocity_ned()
    assert await offboard.is_active()

    await step("offboard.stop", offboard.stop())  # PX4 AUTO.LOITER, ArduCopter BRAKE
    await first("hold", tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
    await step("braking", vehicle_seconds(server, 2.0))
    held_velocity = await tel.velocity_ned()

    await step("land", action.land())
    await first("land mode", tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND)
    await first("disarmed", tel.subscribe_armed(), lambda armed: not armed)
    await first("on ground", tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND)
    assert top.relative_altitude_m == pytest.approx(TAKEOFF_ALT, abs=0.3)
    return Flight(
        sysid,
        start,
        cruise_start,
        cruise_end,
        cruise_seconds,
        cruise_velocity,
        held_velocity,
    )


def check_cruise(flight: Flight, velocity_ne: tuple[float, float], flavour: str) -> None:
    """The vehicle moved in the commanded direction at the commanded speed, then stopped
    (PX4's hold) or slowed down (ArduCopter's BRAKE)."""
    vn, ve = velocity_ne
    speed = math.hypot(vn, ve)
    n, e, d = ned_between(flight.cruise_start, flight.cruise_end)
    along = (n * vn + e * ve) / speed
    across = (e * vn - n * ve) / speed
    # The two positions are MAVSDK's latest at two instants of the server's clock: each may
    # be a stream period (0.1 s) old, and at speedup 5 a host stall of 50 ms wall (this VM
    # has them, up to 0.1 s) is another 0.25 vehicle s. Hence 10%, or 0.5 m when shorter.
    assert along == pytest.approx(speed * flight.cruise_seconds, rel=0.1, abs=0.5)
    assert abs(across) < 0.2 and abs(d) < 0.2
    v = flight.cruise_velocity
    assert v.north_m_s == pytest.approx(vn, abs=0.1)
    assert v.east_m_s == pytest.approx(ve, abs=0.1)
    assert abs(v.down_m_s) < 0.1
    held = flight.held_velocity
    held_speed = math.hypot(held.north_m_s, held.east_m_s)
    if flavour == "px4":
        assert held_speed < 0.1
    else:
        # The ArduCopter SITL's BRAKE is a slow stop: from 2 m/s still 0.51 m/s 2 s later
        # (docs/sim_vehicle.md, Conformance): a quarter of the speed, here a third at most.
        assert held_speed < speed / 3


def run(main: Callable[[], Awaitable[T]]) -> T:
    async def limited() -> T:
        return await asyncio.wait_for(main(), TEST_LIMIT)

    return asyncio.run(limited())


@pytest.mark.parametrize(
    ("flavour", "speed"),
    [("px4", 2.0), ("ardupilot", 2.5)],
    ids=["px4-udpin", "ardupilot-tcpout"],
)
def test_mavsdk_flies_one_vehicle(flavour: str, speed: float) -> None:
    async def main() -> tuple[Flight, tuple[float, float], Any]:
        async with mavsdk_and_server(flavour, 1) as (mavsdk, server):
            system = await step("first_autopilot", mavsdk.first_autopilot(timeout_s=WAIT))
            assert system is not None
            velocity = toward_centre(server, 0, speed)
            flight = await fly(Drone.of(system), server, flavour, velocity)
            return flight, velocity, server.autopilot(0)

    flight, velocity, autopilot = run(main)

    assert flight.sysid == 1
    assert flight.start.relative_altitude_m == pytest.approx(0.0, abs=0.05)
    check_cruise(flight, velocity, flavour)
    assert not autopilot.armed
    assert autopilot.height == pytest.approx(0.0, abs=0.06)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_mavsdk_flies_two_vehicles_at_once(flavour: str) -> None:
    # One MAVSDK instance, one connection per vehicle (the server gives each vehicle its own
    # port), both flown at the same time, each toward the centre from its own home.
    async def main() -> tuple[list[Flight], list[tuple[float, float]]]:
        async with mavsdk_and_server(flavour, 2) as (mavsdk, server):
            systems = await autopilots(mavsdk, 2)
            velocities = [toward_centre(server, i, 1.5) for i in range(2)]
            flights = await asyncio.gather(
                *(
                    fly(Drone.of(s), server, flavour, v)
                    for s, v in zip(systems, velocities, strict=True)
                )
            )
            return list(flights), velocities

    flights, velocities = run(main)

    assert [f.sysid for f in flights] == [1, 2]
    for flight, velocity in zip(flights, velocities, strict=True):
        check_cruise(flight, velocity, flavour)
    (n0, e0), (n1, e1) = velocities
    assert abs(n0 * e1 - e0 * n1) > 0.5  # two directions, not one vehicle seen twice
