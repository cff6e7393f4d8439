"""Fuzzing the MAVLink endpoints: garbage, random valid frames, mutated frames, command
floods and frames for other systems over TCP and the UDP server endpoint; then a flight.

Seeded and bounded (about a second of fuzz traffic). Vehicle 2 takes every command the
fuzzer makes, arming and take-off included; vehicle 1 takes the same traffic less arming,
take-off and parameter writes of real names, so that it is still on the ground with its
own parameters afterwards and flies a normal flight with the endpoint tests' helpers.
"""

from __future__ import annotations

import math
import os
import random
import socket
import struct
import threading
import time
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once
from pymavlink.dialects.v20 import ardupilotmega as mav
from test_mavlink_endpoints import SPEEDUP, Client, speed_over

from missions import load_mission
from sim_vehicle.autopilot import STREAMABLE, default_parameters
from sim_vehicle.mavlink import SIM_CMD_RESET, MavlinkServer, PortPlan, free_base

SEED = 20261213
FUZZ_WALL = 1.0
"""Wall seconds of fuzz traffic in all (a quarter per vehicle and endpoint)."""
SETTLE = 0.3
"""Wall seconds after the fuzz before the vehicle clock is read again."""
CLIMB = 3.0
"""Take-off height (m) of the ArduPilot flight after the fuzz (PX4: MIS_TAKEOFF_ALT, 2.5)."""
CHUNKS = 40
"""TCP writes per vehicle, 20 pieces of traffic each."""
DATAGRAMS = 400
"""UDP datagrams per vehicle, 1 to 3 pieces each."""

KNOWN_COMMANDS = (
    mav.MAV_CMD_COMPONENT_ARM_DISARM,
    mav.MAV_CMD_NAV_TAKEOFF,
    mav.MAV_CMD_NAV_LAND,
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    mav.MAV_CMD_DO_SET_MODE,
    mav.MAV_CMD_SET_MESSAGE_INTERVAL,
    mav.MAV_CMD_REQUEST_MESSAGE,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mav.MAV_CMD_GET_HOME_POSITION,
    SIM_CMD_RESET,
)
FLIGHT_CRITICAL = (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF)
"""Commands vehicle 1 is spared (vehicle 2 gets them)."""
PARAM_NAMES = sorted(set(default_parameters("ardupilot", 1)) | set(default_parameters("px4", 1)))
SPECIAL_FLOATS = (
    math.nan,
    -math.nan,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    1.0,
    -1.0,
    21196.0,
    3.4028234e38,
    -3.4028234e38,
    1.4e-45,
)
INT_RANGES = {
    "int8_t": (-(2**7), 2**7),
    "uint8_t": (0, 2**8),
    "int16_t": (-(2**15), 2**15),
    "uint16_t": (0, 2**16),
    "int32_t": (-(2**31), 2**31),
    "uint32_t": (0, 2**32),
    "int64_t": (-(2**63), 2**63),
    "uint64_t": (0, 2**64),
    "uint8_t_mavlink_version": (0, 2**8),
}


class Fuzzer:
    """Random MAVLink traffic from one seeded ``random.Random``."""

    def __init__(self, rng: random.Random, vehicle: int, spared: bool) -> None:
        self.rng = rng
        self.vehicle = vehicle
        """The system id the traffic is mostly for."""
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.spared = vehicle if spared else None
        """A system id that gets no arming, take-off or real-name parameter writes."""
        self.classes = sorted(mav.mavlink_map.values(), key=lambda c: c.id)
        self.pack_failures = 0

    # ------------------------------------------------------------------ values

    def float32(self) -> float:
        rng = self.rng
        pick = rng.random()
        if pick < 0.3:
            return rng.choice(SPECIAL_FLOATS)
        if pick < 0.6:
            return float(struct.unpack("<f", rng.randbytes(4))[0])  # NaN payloads, subnormals
        return rng.uniform(-1e4, 1e4)

    def value(self, kind: str, length: int) -> Any:
        rng = self.rng
        if kind == "char":
            size = rng.randrange(max(length, 1) + 1)
            return bytes(rng.randrange(1, 256) for _ in range(size))
        if length:
            return [self.value(kind, 0) for _ in range(length)]
        if kind == "float":
            return self.float32()
        if kind == "double":
            return float(struct.unpack("<d", rng.randbytes(8))[0])
        low, high = INT_RANGES[kind]
        if rng.random() < 0.2:
            return rng.choice((low, high - 1, 0, 1))
        return rng.randrange(low, high)

    def target(self) -> int:
        # (e): mostly the vehicle or broadcast, often some other system.
        rng = self.rng
        return self.vehicle if rng.random() < 0.5 else rng.choice((0, 1, 2, 3, 9, 200, 254, 255))

    # ------------------------------------------------------------------ frames

    def _pack(self, msg: Any) -> bytes | None:
        self.mav.srcSystem = self.rng.choice((255, 255, 1, 2, 0, self.rng.randrange(256)))
        self.mav.srcComponent = self.rng.randrange(256)
        try:
            return bytes(msg.pack(self.mav))
        except Exception:  # a value pymavlink cannot pack (e.g. out of its struct's range)
            self.pack_failures += 1
            return None

    def random_message(self) -> bytes | None:
        """(b) a valid MAVLink 2 frame of a random common/ardupilotmega type."""
        cls = self.rng.choice(self.classes)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        kinds = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        fields = {name: self.value(kinds[name], lengths[name]) for name in cls.fieldnames}
        for name in ("target_system", "target_component"):
            if name in fields and self.rng.random() < 0.7:
                fields[name] = self.target() if name == "target_system" else 1
        if cls.id == mav.MAVLINK_MSG_ID_PARAM_SET and self.rng.random() < 0.5:
            fields["param_id"] = self.rng.choice(PARAM_NAMES).encode()
        if self._spare(cls.id, fields):
            return None
        return self._pack(cls(**fields))

    def command(self) -> bytes | None:
        """(d) COMMAND_LONG (or COMMAND_INT) with a random or known id and wild params."""
        rng = self.rng
        command = rng.choice(KNOWN_COMMANDS) if rng.random() < 0.7 else rng.randrange(2**16)
        params = [self.float32() for _ in range(7)]
        if command in KNOWN_COMMANDS and rng.random() < 0.6:
            # Values that mean something (arm, force, modes, message ids), so that the
            # wild ones elsewhere reach deep into the handlers.
            params[0] = rng.choice((0.0, 1.0, 1.0, 129.0, 4.0, math.nan))
            params[1] = rng.choice((0.0, 21196.0, 4.0, 6.0, math.inf))
            params[2] = rng.choice((0.0, 2.0, 3.0, -math.inf))
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and rng.random() < 0.5:
            params[0] = float(rng.choice(STREAMABLE))
        target = self.target()
        fields: dict[str, Any] = {
            "target_system": target,
            "target_component": rng.choice((0, 1, 1, 1, 7)),
        }
        if rng.random() < 0.8:
            cls: Any = mav.MAVLink_command_long_message
            names = [f"param{i}" for i in range(1, 8)]
            fields.update(command=command, confirmation=rng.randrange(256))
        else:
            cls = mav.MAVLink_command_int_message
            names = ["param1", "param2", "param3", "param4", "x", "y", "z"]
            params[4:6] = [rng.randrange(-(2**31), 2**31) for _ in range(2)]
            fields.update(
                command=command,
                frame=rng.randrange(256),
                current=rng.randrange(256),
                autocontinue=rng.randrange(256),
            )
        fields.update(zip(names, params, strict=True))
        if self._spare(cls.id, fields):
            return None
        return self._pack(cls(**fields))

    def _spare(self, msg_id: int, fields: dict[str, Any]) -> bool:
        """Whether a frame would change the spared vehicle's flight state or parameters."""
        if self.spared is None or fields.get("target_system") not in (0, self.spared):
            return False
        if fields.get("target_component") not in (0, 1):
            return False
        if msg_id in (mav.MAVLINK_MSG_ID_COMMAND_LONG, mav.MAVLINK_MSG_ID_COMMAND_INT):
            return fields["command"] in FLIGHT_CRITICAL
        if msg_id == mav.MAVLINK_MSG_ID_PARAM_SET:
            return fields["param_id"].split(b"\0")[0].decode("latin-1") in PARAM_NAMES
        return False

    def mutate(self, frame: bytes) -> bytes:
        """(c) a broken copy of a valid frame."""
        rng = self.rng
        data = bytearray(frame)
        how = rng.randrange(6)
        if how == 0:  # bit flips
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        elif how == 1:  # truncation
            del data[rng.randrange(1, len(data)) :]
        elif how == 2:  # payload length byte changed
            data[1] = rng.randrange(256)
        elif how == 3:  # duplicated bytes
            at = rng.randrange(len(data))
            data[at:at] = data[at : at + rng.randint(1, 8)]
        elif how == 4:  # wrong CRC
            data[-2] ^= rng.randrange(1, 256)
        else:  # a header from one frame and garbage after it
            data[10:] = rng.randbytes(len(data) - 10)
        return bytes(data)

    def traffic(self, n: int) -> list[bytes]:
        """n pieces of mixed traffic: (a) garbage, (b) frames, (c) mutations, (d) commands."""
        out: list[bytes] = []
        rng = self.rng
        while len(out) < n:
            pick = rng.random()
            if pick < 0.1:
                piece: bytes | None = rng.randbytes(rng.randrange(1, 600))
            elif pick < 0.2:
                piece = b"\xfd" + rng.randbytes(rng.randrange(0, 40))  # magic, then noise
            elif pick < 0.5:
                piece = self.random_message()
            elif pick < 0.75:
                frame = self.random_message() or self.command()
                piece = None if frame is None else self.mutate(frame)
            else:
                piece = self.command()
            if piece:
                out.append(piece)
        return out


def drain(sock: socket.socket) -> None:
    """Read and drop whatever the server has sent so far (its replies and telemetry)."""
    with_timeout = sock.gettimeout()
    sock.setblocking(False)
    try:
        while sock.recv(1 << 16):
            pass
    except (BlockingIOError, OSError):
        pass
    finally:
        sock.settimeout(with_timeout)


class ClockWatch(threading.Thread):
    """Samples the vehicle clock every 20 ms of wall time: the longest stall it saw, and
    which vehicles it saw armed."""

    def __init__(self, server: MavlinkServer) -> None:
        super().__init__(daemon=True)
        self.server = server
        self.halt = threading.Event()
        self.longest_stall = 0.0
        self.armed: set[int] = set()
        """Vehicles (0-based) seen armed."""

    def run(self) -> None:
        last_now, since = self.server.now, time.monotonic()
        while not self.halt.wait(0.02):
            for i in range(len(self.server.vehicles)):
                if self.server.autopilot(i).armed:
                    self.armed.add(i)
            now, wall = self.server.now, time.monotonic()
            if now != last_now:
                last_now, since = now, wall
            self.longest_stall = max(self.longest_stall, wall - since)


def fuzz_tcp(port: int, chunks: list[bytes], wall: float) -> None:
    """Send pre-made chunks to a TCP server, spread evenly over ``wall`` seconds."""
    with socket.create_connection(("127.0.0.1", port), timeout=2.0) as sock:
        start = time.monotonic()
        for k, chunk in enumerate(chunks):
            sock.sendall(chunk)
            drain(sock)
            time.sleep(max(0.0, start + wall * (k + 1) / len(chunks) - time.monotonic()))


def fuzz_udp(port: int, datagrams: list[bytes], wall: float) -> None:
    """Send pre-made datagrams to a UDP server endpoint, spread over ``wall`` seconds."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        start = time.monotonic()
        for k, datagram in enumerate(datagrams):
            sock.sendto(datagram, ("127.0.0.1", port))
            if k % 10 == 9:
                drain(sock)
                time.sleep(max(0.0, start + wall * (k + 1) / len(datagrams) - time.monotonic()))


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_fuzzed_links_keep_the_clock_and_the_vehicle_flies_after(flavour: str) -> None:
    # Prepare: two vehicles, TCP servers and UDP server endpoints; a clock watcher.
    rng = random.Random(f"{SEED}-{flavour}")
    tcp = free_base(10, 2)
    udp = free_base(1, 2)
    server = MavlinkServer(
        load_mission("quick"),
        n_vehicles=2,
        flavour=flavour,  # type: ignore[arg-type]
        speedup=SPEEDUP,
        ports=PortPlan(tcp, 10, None, udp),
    )
    server.start()
    watch = ClockWatch(server)
    try:
        # Made before the clock is measured: generating it here would take the server's GIL.
        traffic = []
        for vehicle in (2, 1):
            fuzzer = Fuzzer(rng, vehicle, spared=vehicle == 1)
            chunks = [b"".join(fuzzer.traffic(20)) for _ in range(CHUNKS)]
            datagrams = [b"".join(fuzzer.traffic(rng.randint(1, 3))) for _ in range(DATAGRAMS)]
            assert fuzzer.pack_failures < 50
            traffic.append((vehicle, chunks, datagrams))
        sent = sum(len(b) for _, c, d in traffic for b in c + d)
        watch.start()
        start_now, start_wall = server.now, time.monotonic()

        # Execute: vehicle 2 gets everything, vehicle 1 is spared flight-critical frames;
        # each is fuzzed over TCP, then over UDP.
        for vehicle, chunks, datagrams in traffic:
            fuzz_tcp(tcp + 10 * (vehicle - 1), chunks, FUZZ_WALL / 4)
            fuzz_udp(udp + vehicle - 1, datagrams, FUZZ_WALL / 4)
        # The clock may lag a busy loop by up to 0.25 s (then it slows, counting late_ticks)
        # and catches up once the loop is free again; measure after it has.
        time.sleep(SETTLE)
        end_now, end_wall = server.now, time.monotonic()
        watch.halt.set()
        watch.join()

        # Assert: alive, its clock kept running, and the bad input was seen and counted.
        # The clock's pace is a speed, and speed is for benchmarks: on a loaded 2-core host
        # the garbage's parsing at speedup 10 has made the loop a quarter second late now
        # and then (late_ticks 1 or 2) and the clock 25% slow over the burst. A clock that
        # stopped, or a loop stuck in bad input, fails here.
        assert server._thread is not None and server._thread.is_alive()
        rate = (end_now - start_now) / (end_wall - start_wall)
        note = f"vehicle clock ran {rate:.2f}x wall, {server.late_ticks} late ticks"
        assert rate > 0.5 * SPEEDUP, note
        assert watch.longest_stall < 1.0, note
        for i in range(2):
            counters = server.counters(i)
            ignored = server.autopilot(i).counters
            assert counters.bad_data > 50, counters
            assert counters.frames > 200, counters
            assert ignored.other_system > 20 and ignored.unhandled > 20, ignored
            assert counters.handler_errors == 0, counters
        assert sent > 10_000
        state = server.world.state
        assert np.all(np.isfinite(state.positions)) and np.all(np.isfinite(state.velocities))
        heights = state.positions[:, 2] - server.world.ground(state.positions)
        assert np.all(heights >= -1e-9) and np.all(heights <= server.mission.area.altitude.max)
        assert 0 not in watch.armed and not server.autopilot(0).armed  # it was spared

        fly_after_fuzz(server, tcp, flavour)
        assert server._thread is not None and server._thread.is_alive()
    finally:
        watch.halt.set()
        server.stop()


def fly_after_fuzz(server: MavlinkServer, port: int, flavour: str) -> None:
    """Vehicle 1 over a fresh TCP client: mode, arm, takeoff, 2 m/s north or south, land."""
    gcs = Client(f"tcp:127.0.0.1:{port}")
    try:
        # Undo what the fuzz may have set: stream intervals back to their defaults.
        for msg_id in server.autopilot(0).streamable:
            result = gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 0)
            assert result == mav.MAV_RESULT_ACCEPTED
        gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 5e4)
        gcs.command(1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2e5)
        gcs.heartbeat(1, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

        if flavour == "ardupilot":
            assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
            gcs.heartbeat(1, lambda m: m.custom_mode == 4)
        else:  # a mode PX4 arms in (the fuzz may have left it in any)
            loiter = gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 129, 4, 3)  # AUTO.LOITER
            assert loiter == mav.MAV_RESULT_ACCEPTED
        assert gcs.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        gcs.heartbeat(1, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        altitude = CLIMB if flavour == "ardupilot" else math.nan  # PX4: MIS_TAKEOFF_ALT
        takeoff = gcs.command(1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude)
        assert takeoff == mav.MAV_RESULT_ACCEPTED
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_IN_AIR)
        height = CLIMB if flavour == "ardupilot" else server.autopilot(0).param("MIS_TAKEOFF_ALT")
        top = gcs.wait("LOCAL_POSITION_NED")
        assert top.z == pytest.approx(-height, abs=0.2)

        # 2 m/s north or south, whichever way the area's middle is (its edge stops it).
        (_, _), (n0, n1) = server.mission.area.bounds
        north = 2.0 if server.world.homes[0][1] < (n0 + n1) / 2 else -2.0
        if flavour == "px4":  # setpoints first, then OFFBOARD
            gcs.fly_velocity(1, (north, 0.0, 0.0), 0.5)
            assert gcs.command(1, mav.MAV_CMD_DO_SET_MODE, 129, 6, 0) == mav.MAV_RESULT_ACCEPTED
        # 4 s, of which the speed is read over the last: on a busy machine the vehicle clock
        # lags the wall's, and after 2.5 s the vehicle was still accelerating (1.87 m/s).
        moving = gcs.fly_velocity(1, (north, 0.0, 0.0), 4.0)
        vn, ve, vd = speed_over(moving, 1.0)
        assert vn == pytest.approx(north, abs=0.1)
        assert abs(ve) < 0.05 and abs(vd) < 0.05

        assert gcs.command(1, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND)
        gcs.heartbeat(1, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert server.autopilot(0).height == pytest.approx(0.0, abs=0.06)
    finally:
        gcs.close()
