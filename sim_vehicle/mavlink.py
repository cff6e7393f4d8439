"""MAVLink endpoints for n simulated vehicles of one shared world, stepped by one clock.

One asyncio loop runs everything: the physics clock (fixed rate, real time times the
speedup), a TCP server per vehicle (ArduPilot SITL style, several clients at once), a UDP
endpoint that sends to a listening client (PX4 SITL style) and a UDP endpoint that answers
whoever talks to it. Every link has its own pymavlink parser; frames that are garbage,
corrupt, MAVLink 1 or for another system are counted and dropped, and nothing a client
sends can stop the clock. The port plan is in docs/sim_vehicle.md.

``MavlinkServer.start()`` runs it on a background thread (tests, notebooks);
``MavlinkServer.serve()`` runs it in the caller's loop (the command line).

The world it steps is sim_vehicle.sim_world's ``SimWorld``, the port plan
sim_vehicle.ports', and a link (parser, queued frames, datagrams, counters)
sim_vehicle.links'; their names are importable from here too.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from missions import Mission
from sim_vehicle.autopilot import Autopilot
from sim_vehicle.autopilot_config import PROFILES, AutopilotConfig, Flavour, Message
from sim_vehicle.links import MAX_DATAGRAM as MAX_DATAGRAM
from sim_vehicle.links import (
    TCP_CHANNEL,
    UDP_CLIENT_CHANNEL,
    UDP_SERVER_CHANNEL,
    Link,
    LinkCounters,
    datagrams,
    new_parser,
    signing_timestamp,
)
from sim_vehicle.ports import PortPlan
from sim_vehicle.ports import free_base as free_base
from sim_vehicle.sim_world import SimWorld
from sim_vehicle.streams import CHANNELS as CHANNELS
from sim_vehicle.world import MapState
from swarm_common.arrays import FloatArray
from swarm_common.geodesy import GeodeticFrame
from swarm_common.payload import encode_gas, encode_layout, encode_nearest, encode_neighbours

__all__ = ["LinkCounters", "MavlinkServer", "PortPlan", "SimWorld"]

log = logging.getLogger(__name__)

MAVLINK2_MAGIC = 0xFD
TCP_BUFFER_LIMIT = 1 << 20
"""Bytes queued to a TCP client that does not read before its frames are dropped."""
MAX_UDP_PEERS = 8
"""Peers a UDP endpoint remembers; the oldest is forgotten first."""
LOG_PERIOD = 5.0
"""Seconds between two log lines about bad input on one vehicle."""
PAYLOAD_RATE = 5.0
"""Default Hz (vehicle clock) of each vehicle's payload: gas, nearest object, neighbours."""
LAYOUT_PERIOD = 5.0
"""Vehicle seconds between two sensor layouts (0.2 Hz); a new link gets one at once."""


SIM_CMD_RESET = mavlink.MAV_CMD_USER_1
"""31010, from MAVLink's user-defined command range: the simulator's episode reset."""
RESET_WORLD, RESET_VEHICLE = 0, 1
"""SIM_CMD_RESET param 1: the whole world (every vehicle) or only the commanded vehicle."""
MAP_SCHEDULE, MAP_KEEP, MAP_NEW = 0, 1, 2
"""SIM_CMD_RESET param 2: the mission's map schedule, this map, or a new map now."""


def _whole(value: float) -> int | None:
    """A command parameter as an integer choice: None for NaN, -1 for a non-integer."""
    if math.isnan(value):
        return None
    return int(value) if math.isfinite(value) and value == int(value) else -1


def _startup(profile: str, **delays: float | None) -> dict[str, float]:
    """The start-up of ``profile`` (``PROFILES``) with the delays that are given (not
    None) in its place: ``AutopilotConfig`` fields by name."""
    if profile not in PROFILES:
        raise ValueError(f"profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
    return {**PROFILES[profile], **{k: v for k, v in delays.items() if v is not None}}


def _check_rates(n: int, speedup: float, physics_rate: float, payload_rate: float) -> None:
    """Raise ValueError, naming the argument, for a vehicle count or rate out of range."""
    if not 1 <= n <= 254:
        raise ValueError(f"n_vehicles: expected 1..254 (one MAVLink system id each), got {n}")
    if not speedup > 0:
        raise ValueError(f"speedup: expected > 0, got {speedup}")
    if not physics_rate > 0:
        raise ValueError(f"physics_rate: expected > 0 Hz, got {physics_rate}")
    if not payload_rate >= 0:
        raise ValueError(f"payload_rate: expected >= 0 Hz (0: off), got {payload_rate}")


@dataclass
class _Vehicle:
    index: int
    autopilot: Autopilot
    counters: LinkCounters = field(default_factory=LinkCounters)
    links: list[Link] = field(default_factory=list)
    last_log: float = -LOG_PERIOD


class _UdpEndpoint(asyncio.DatagramProtocol):
    """A UDP socket of one vehicle: fixed peers (PX4 style) plus peers learned by listening."""

    def __init__(self, server: MavlinkServer, vehicle: _Vehicle, fixed: tuple[str, int] | None):
        self.server = server
        self.vehicle = vehicle
        self.fixed = fixed
        self.transport: asyncio.DatagramTransport | None = None
        self.peers: dict[tuple[str, int], Link] = {}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # asyncio hands a datagram endpoint a DatagramTransport.
        self.transport = cast(asyncio.DatagramTransport, transport)
        if self.fixed is not None:
            self._peer(self.fixed)

    def _peer(self, addr: tuple[str, int]) -> Link:
        link = self.peers.get(addr)
        if link is None:
            if len(self.peers) >= MAX_UDP_PEERS:
                oldest = next(a for a in self.peers if a != self.fixed)
                self.vehicle.links.remove(self.peers.pop(oldest))
            link = Link(
                lambda frames: self._sendto(frames, addr),
                f"udp {addr[0]}:{addr[1]}",
                self.server.signing_key,
                UDP_CLIENT_CHANNEL if self.fixed is not None else UDP_SERVER_CHANNEL,
            )
            self.peers[addr] = link
            self.vehicle.links.append(link)
        return link

    def _sendto(self, frames: list[bytes], addr: tuple[str, int]) -> None:
        if self.transport is not None:
            for datagram in datagrams(frames):
                self.transport.sendto(datagram, addr)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.server._receive(self.vehicle, self._peer(addr[:2]), data)

    def error_received(self, exc: Exception) -> None:
        # An ICMP "port unreachable" from a client not listening yet: normal for UDP.
        log.debug("vehicle %d udp: %s", self.vehicle.index, exc)


class MavlinkServer:
    """n MAVLink vehicles of one mission's world behind TCP and UDP endpoints."""

    def __init__(
        self,
        mission: Mission,
        *,
        n_vehicles: int | None = None,
        flavour: Flavour = "ardupilot",
        speedup: float = 1.0,
        physics_rate: float = 50.0,
        ports: PortPlan | None = None,
        seed: int = 0,
        payload_rate: float = PAYLOAD_RATE,
        signing_key: bytes | None = None,
        profile: str = "instant",
        gps_delay: float | None = None,
        ekf_delay: float | None = None,
        home_delay: float | None = None,
        prearm_delay: float | None = None,
        telemetry_delay: float | None = None,
        rc_throttle: int | None = None,
        truth_file: Path | None = None,
    ) -> None:
        """``truth_file``: each map's ground truth (``SimWorld.truth``) is appended there as a JSON
        line, at start and after every world reset, for a client that judges success (``companion
        swarm``); nothing of it goes over MAVLink. ``profile`` names a start-up (``PROFILES``:
        ``instant``, the default, is ready at once; ``arducopter-sitl`` boots as the ArduCopter
        SITL does); the delays, vehicle seconds from boot to a GPS fix, a good position estimate,
        home, passing sensor checks and streaming, and the RC's throttle (``AutopilotConfig``)
        override it."""
        startup = _startup(
            profile,
            gps_delay=gps_delay,
            ekf_delay=ekf_delay,
            home_delay=home_delay,
            prearm_delay=prearm_delay,
            telemetry_delay=telemetry_delay,
            rc_throttle=rc_throttle,
        )
        n = mission.swarm.n_uavs if n_vehicles is None else n_vehicles
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key: a MAVLink 2 key is 32 bytes, got {len(signing_key)}")
        self.signing_key = signing_key
        """With a key, every frame out is signed, and unsigned or wrongly signed frames in
        are dropped (``LinkCounters.bad_signature``)."""
        _check_rates(n, speedup, physics_rate, payload_rate)
        self.ports = ports if ports is not None else PortPlan()
        self.ports.check(n)
        self.mission = mission
        self.flavour: Flavour = flavour
        self.speedup = speedup
        self.dt = 1.0 / physics_rate
        self.world = SimWorld(mission, n, np.random.default_rng(seed))
        origin = mission.area.origin
        self.vehicles = [
            self._new_vehicle(i, home, startup) for i, home in enumerate(self.world.homes)
        ]
        self.now = 0.0
        """Vehicle-clock seconds since start."""
        self.payload_rate = payload_rate
        """Hz (vehicle clock) of the payload messages; 0 sends none."""
        self.frame = GeodeticFrame(lat=origin.lat, lon=origin.lon, alt=origin.alt)
        self._next_payload = 0.0
        self._next_layout = 0.0
        self.late_ticks = 0
        """Ticks the clock ran more than a quarter second of wall time late."""
        self._ticks = 0
        self._reset_tick = -1
        """The tick of the last world reset: at most one per tick, so that a flood of
        resets cannot hold up the clock."""
        self._stop: asyncio.Event | None = None
        self.truth_file = truth_file
        self._write_truth()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._closers: list[Callable[[], None]] = []
        self._client_tasks: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    def _new_vehicle(self, i: int, home: FloatArray, startup: dict[str, float]) -> _Vehicle:
        """Vehicle i (system id i + 1) on the ground at ``home``, its autopilot signing
        with the server's key and answering SIM_CMD_RESET."""
        mission = self.mission
        origin = mission.area.origin
        config = AutopilotConfig(
            system_id=i + 1,
            flavour=self.flavour,
            origin=(origin.lat, origin.lon, origin.alt),
            home_enu=(float(home[0]), float(home[1]), float(home[2])),
            max_speed=mission.safety.max_speed,
            max_altitude=mission.area.altitude.max,
            max_accel=mission.safety.max_accel,
            gps_delay=startup.get("gps_delay", 0.0),
            ekf_delay=startup.get("ekf_delay", 0.0),
            home_delay=startup.get("home_delay"),
            prearm_delay=startup.get("prearm_delay"),
            telemetry_delay=startup.get("telemetry_delay", 0.0),
            rc_throttle=round(startup.get("rc_throttle", 1500)),
            wind_noise_std=mission.sensors.wind_noise_std,
        )
        autopilot = Autopilot(config)
        signing_key = self.signing_key
        if signing_key is not None:
            autopilot.mav.signing.secret_key = signing_key
            autopilot.mav.signing.sign_outgoing = True
            autopilot.mav.signing.timestamp = signing_timestamp()
        vehicle = _Vehicle(i, autopilot)
        autopilot.add_command(SIM_CMD_RESET, functools.partial(self._cmd_sim_reset, vehicle))
        return vehicle

    # ---------------------------------------------------------------- running

    def counters(self, i: int) -> LinkCounters:
        """Input accounting of vehicle i."""
        return self.vehicles[i].counters

    def autopilot(self, i: int) -> Autopilot:
        """Vehicle i's autopilot (for inspection; change it only from the server's loop)."""
        return self.vehicles[i].autopilot

    async def serve(self, ready: Callable[[], None] | None = None) -> None:
        """Open the endpoints, then run the clock until ``stop()``."""
        self._loop = asyncio.get_running_loop()
        self._stop = stop = asyncio.Event()
        try:
            await self._open()
            if ready is not None:
                ready()
            await self._clock(stop)
        finally:
            for close in self._closers:
                with contextlib.suppress(Exception):
                    close()
            self._closers.clear()
            for writer in list(self._writers):
                writer.close()
            # Closed writers end their readers; a reader that hangs on is cancelled.
            clients = [task for task in self._client_tasks if not task.done()]
            if clients:
                _, pending = await asyncio.wait(clients, timeout=1.0)
                for task in pending:
                    task.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
            self._client_tasks.clear()

    def start(self, timeout: float = 10.0) -> None:
        """Run ``serve()`` on a background thread; return once every endpoint is open."""
        opened = threading.Event()
        failure: list[BaseException] = []

        def main() -> None:
            try:
                asyncio.run(self.serve(opened.set))
            except BaseException as exc:  # handed to the starting thread
                failure.append(exc)
                opened.set()

        self._thread = threading.Thread(target=main, name="sim-vehicle", daemon=True)
        self._thread.start()
        if not opened.wait(timeout):
            raise RuntimeError("MavlinkServer.start: endpoints did not open in time")
        if failure:
            raise failure[0]

    def stop(self) -> None:
        """Stop the clock and close every endpoint (from any thread)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)
            self._thread = None

    def __enter__(self) -> MavlinkServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        host = self.ports.host
        for vehicle in self.vehicles:
            i = vehicle.index
            if (port := self.ports.tcp(i)) is not None:
                tcp = await asyncio.start_server(
                    functools.partial(self._tcp_client, vehicle), host, port
                )
                self._closers.append(tcp.close)
            if (port := self.ports.udp_client(i)) is not None:
                transport, _ = await loop.create_datagram_endpoint(
                    functools.partial(_UdpEndpoint, self, vehicle, (host, port)),
                    local_addr=(host, 0),
                )
                self._closers.append(transport.close)
            if (port := self.ports.udp_server(i)) is not None:
                transport, _ = await loop.create_datagram_endpoint(
                    functools.partial(_UdpEndpoint, self, vehicle, None), local_addr=(host, port)
                )
                self._closers.append(transport.close)

    async def _tcp_client(
        self, vehicle: _Vehicle, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        peer = writer.get_extra_info("peername")

        def send(frames: list[bytes]) -> None:
            if writer.is_closing():
                return
            if writer.transport.get_write_buffer_size() > TCP_BUFFER_LIMIT:
                vehicle.counters.dropped_out += len(frames)
                return
            writer.write(b"".join(frames))

        task = asyncio.current_task()
        if task is not None:
            self._client_tasks.add(task)
            task.add_done_callback(self._client_tasks.discard)
        link = Link(send, f"tcp {peer}", self.signing_key, TCP_CHANNEL)
        vehicle.links.append(link)
        vehicle.counters.clients += 1
        self._writers.add(writer)
        try:
            while data := await reader.read(4096):
                self._receive(vehicle, link, data)
        except (ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            # Only serve() cancels, when shutting down; asyncio's stream callback in 3.11
            # would log a cancelled client task as an error.
            pass
        finally:
            vehicle.counters.clients -= 1
            vehicle.links.remove(link)
            self._writers.discard(writer)
            writer.close()

    def _receive(self, vehicle: _Vehicle, link: Link, data: bytes) -> None:
        """Parse a chunk from one link and hand its good frames to the autopilot."""
        counters = vehicle.counters
        try:
            messages = link.parser.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises on some malformed input even when robust
            counters.bad_data += 1
            link.parser = new_parser(link.signing_key)
            self._log_bad(vehicle, f"parser error on {link.name}: {exc}")
            return
        autopilot = vehicle.autopilot
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    counters.bad_signature += 1
                    self._log_bad(vehicle, f"unsigned or badly signed frame on {link.name}")
                    continue
                counters.bad_data += 1
                self._log_bad(vehicle, f"bad data on {link.name}")
                continue
            if msg.get_msgbuf()[0] != MAVLINK2_MAGIC:
                counters.mavlink1 += 1
                self._log_bad(vehicle, f"MAVLink 1 frame on {link.name}")
                continue
            counters.frames += 1
            link.heard = True
            try:
                replies = autopilot.handle(msg, self.now, link.channel)
            except Exception as exc:  # one bad message must not take the vehicle down
                counters.handler_errors += 1
                log.warning("vehicle %d: %s raised %r", vehicle.index, msg.get_type(), exc)
                continue
            for reply in replies:
                link.send_bytes(reply.pack(autopilot.mav))
        link.flush()

    def _log_bad(self, vehicle: _Vehicle, what: str) -> None:
        wall = time.monotonic()
        if wall - vehicle.last_log >= LOG_PERIOD:
            vehicle.last_log = wall
            c = vehicle.counters
            log.info(
                "vehicle %d: %s (so far: %d bad, %d MAVLink 1)",
                vehicle.index,
                what,
                c.bad_data,
                c.mavlink1,
            )

    # ------------------------------------------------------------------ clock

    async def _clock(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        period = self.dt / self.speedup
        self._tick(0.0)
        deadline = loop.time()
        while not stop.is_set():
            deadline += period
            delay = deadline - loop.time()
            if delay < -0.25:
                # Too slow for real time x speedup: let the vehicle clock slow down rather
                # than run a burst of catch-up ticks that would starve the links.
                self.late_ticks += 1
                deadline = loop.time()
            await asyncio.sleep(max(0.0, delay))
            if not stop.is_set():
                self._tick(self.dt)

    def _tick(self, dt: float) -> None:
        """One physics step: setpoints -> world -> autopilots -> telemetry on every link."""
        self._ticks += 1
        if dt > 0:
            setpoints = np.stack([v.autopilot.velocity_command_enu for v in self.vehicles])
            floor = np.array([v.autopilot.keeps_altitude_floor for v in self.vehicles])
            self.world.step(setpoints, dt, floor)
            self.now += dt
            self._collisions()
        state = self.world.state
        ground = self.world.ground(state.positions)
        # One vectorized geodetic conversion for every vehicle (pymap3d costs the same for
        # one point as for fifty) instead of one per position message, made only on a tick
        # on which some vehicle sends its position (0.7 ms here: 500 ticks a wall second
        # at speedup 10 made it a third of a core).
        lla = _TickGeodetic(self.frame, state.positions)
        # Every vehicle's own noisy estimate of the wind now (what its WIND / WIND_COV says).
        wind = self.world.wind_estimates()
        for vehicle in self.vehicles:
            i = vehicle.index
            autopilot = vehicle.autopilot
            autopilot.update(
                self.now,
                state.positions[i],
                state.velocities[i],
                float(ground[i]),
                lla=functools.partial(lla.of, i),
                wind_enu=wind[i],
            )
            # Like ArduPilot SITL, a vehicle says nothing until someone listens; its events
            # wait (a few) in the autopilot's outbox.
            if vehicle.links:
                self._broadcast_events(vehicle, autopilot.events(self.now))
                for channel in {link.channel for link in vehicle.links}:
                    due = autopilot.due(self.now, channel)
                    if due:
                        self._broadcast(vehicle, due, channel)
        self._payload_tick()
        for vehicle in self.vehicles:
            for link in vehicle.links:
                link.flush()

    def _collisions(self) -> None:
        tower_hit, uav_hit = self.world.contacts()
        if not (tower_hit.any() or uav_hit.any()):
            return
        crash = self.mission.episode.end_on_collision
        positions = self.world.state.positions
        for i in np.flatnonzero(tower_hit | uav_hit):
            if tower_hit[i]:
                what = "a tower"
            else:
                others = np.delete(np.arange(self.world.n_vehicles), i)
                gaps = np.linalg.norm(positions[others] - positions[i], axis=1)
                what = f"vehicle {int(others[gaps.argmin()]) + 1}"
            self.vehicles[i].autopilot.collide(what, crash)

    # ---------------------------------------------------------------- episodes

    def _cmd_sim_reset(self, vehicle: _Vehicle, params: tuple[float, ...], msg: Message) -> int:
        """SIM_CMD_RESET (docs/sim_vehicle.md, "Episodes"): a new episode for the whole
        world or this vehicle, with the map kept, scheduled or new."""
        scope, map_choice = _whole(params[0]), _whole(params[1])
        autopilot = vehicle.autopilot
        if scope == RESET_VEHICLE:
            if map_choice not in (None, MAP_SCHEDULE):
                autopilot.statustext("Reset: a vehicle reset keeps the map (param 2 = 0)")
                return mavlink.MAV_RESULT_DENIED
            east, north = params[4], params[5]
            if math.isnan(east) != math.isnan(north):
                autopilot.statustext("Reset: params 5, 6 are both a point or both NaN")
                return mavlink.MAV_RESULT_DENIED
            where = None if math.isnan(east) else (east, north)
            try:
                home = self.world.place(vehicle.index, where)
            except ValueError as exc:
                autopilot.statustext(f"Reset: {exc}"[:50])
                return mavlink.MAV_RESULT_DENIED
            autopilot.reset(home)
            return mavlink.MAV_RESULT_ACCEPTED
        if scope != RESET_WORLD:
            autopilot.statustext("Reset: param 1 is 0 (world) or 1 (vehicle)")
            return mavlink.MAV_RESULT_DENIED
        if self._reset_tick == self._ticks:
            autopilot.statustext("Reset: one world reset per physics step")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        new_map: MapState | None
        if map_choice in (None, MAP_SCHEDULE):
            new_map = None
        elif map_choice == MAP_KEEP:
            new_map = self.world.swarm.map
        elif map_choice == MAP_NEW:
            seed = params[2]
            if not (math.isnan(seed) or (seed >= 0 and seed == int(seed))):
                autopilot.statustext("Reset: param 3 (map seed) is NaN or an integer >= 0")
                return mavlink.MAV_RESULT_DENIED
            new_map = self.world.swarm.draw_map(None if math.isnan(seed) else int(seed))
        else:
            autopilot.statustext("Reset: param 2 is 0 (schedule), 1 (keep) or 2 (new map)")
            return mavlink.MAV_RESULT_DENIED
        self._reset_tick = self._ticks
        homes = self.world.reset(new_map)
        self._write_truth()
        for other in self.vehicles:
            other.autopilot.reset(homes[other.index])
            other.autopilot.episode_report(self.world.episode, self.world.map_number)
        log.info("episode %d on map %d", self.world.episode, self.world.map_number)
        return mavlink.MAV_RESULT_ACCEPTED

    def _write_truth(self) -> None:
        if self.truth_file is not None:
            with self.truth_file.open("a") as fh:
                fh.write(json.dumps(self.world.truth()) + "\n")

    def _broadcast_events(self, vehicle: _Vehicle, messages: list[Message]) -> None:
        """Events to every link; ArduPilot's STATUSTEXTs only to links that have heard from
        their client (as the SITL: MAVLINK_NOTES)."""
        if self.flavour != "ardupilot" or all(link.heard for link in vehicle.links):
            self._broadcast(vehicle, messages)
            return
        texts = [m for m in messages if m.get_type() == "STATUSTEXT"]
        self._broadcast(vehicle, [m for m in messages if m.get_type() != "STATUSTEXT"])
        mav = vehicle.autopilot.mav
        for msg in texts:
            data = msg.pack(mav)
            for link in vehicle.links:
                if link.heard:
                    link.send_bytes(data)

    def _broadcast(
        self, vehicle: _Vehicle, messages: list[Message], channel: int | None = None
    ) -> None:
        """Pack each message once and queue it on every link (of ``channel`` only)."""
        links = [k for k in vehicle.links if channel is None or k.channel == channel]
        if not messages or not links:
            return
        mav = vehicle.autopilot.mav
        for msg in messages:
            data = msg.pack(mav)
            for link in links:
                link.send_bytes(data)

    # ---------------------------------------------------------------- payload

    def _payload_tick(self) -> None:
        """At ``payload_rate``: every vehicle's payload (docs/payload.md) on all its links."""
        if self.payload_rate <= 0 or self.now < self._next_payload - 1e-9:
            return
        period = 1.0 / self.payload_rate
        self._next_payload += period
        if self._next_payload <= self.now:  # the rate is above the physics rate
            self._next_payload = self.now + period
        listened = [v for v in self.vehicles if v.links]
        if not listened:
            return
        layout_due = self.now >= self._next_layout - 1e-9
        if layout_due:
            self._next_layout = self.now + LAYOUT_PERIOD
        time_usec = round(self.now * 1e6)
        gas, offset, clearance = self.world.sense()
        positions = self.world.state.positions
        ids = np.arange(1, self.world.n_vehicles + 1)
        # Every vehicle's ADSB_VEHICLE is the same for all its neighbours: encode each one
        # once (one geodetic conversion for all), pack it per sender below.
        adsb = encode_neighbours(self.vehicles[0].autopilot.mav, positions, ids, self.frame)
        for vehicle in listened:
            i = vehicle.index
            autopilot = vehicle.autopilot
            mav = autopilot.mav
            fresh = [link for link in vehicle.links if layout_due or not link.has_layout]
            if fresh:
                layout = encode_layout(mav, self.world.swarm.sensors.offsets, time_usec)
                for data in [msg.pack(mav) for msg in layout]:
                    for link in fresh:
                        link.send_bytes(data)
                for link in fresh:
                    link.has_layout = True
            messages = [
                *encode_gas(mav, gas[i], time_usec),
                encode_nearest(
                    mav,
                    offset[i],
                    float(clearance[i]),
                    time_usec,
                    body_rpy=(0.0, 0.0, autopilot.yaw),
                ),
                *adsb[:i],
                *adsb[i + 1 :],
            ]
            self._broadcast(vehicle, messages)


class _TickGeodetic:
    """Every vehicle's (lat, lon, alt) at one tick, converted in one call the first time
    a vehicle needs its own (``Autopilot.update``'s ``lla``)."""

    def __init__(self, frame: GeodeticFrame, positions: FloatArray) -> None:
        self._frame = frame
        self._positions = positions.copy()
        self._lla: FloatArray | None = None

    def of(self, i: int) -> tuple[float, float, float]:
        if self._lla is None:
            self._lla = self._frame.to_geodetic(self._positions)
        row = self._lla[i]
        return float(row[0]), float(row[1]), float(row[2])
