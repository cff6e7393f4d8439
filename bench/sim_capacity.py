"""How many MAVLink vehicles one sim_vehicle server keeps in real time, and how fast 10 go.

One ``MavlinkServer`` (ArduPilot flavour, 50 Hz physics, default payload at 5 Hz) runs on
its background thread in this process; the ground stations run in a second process
(multiprocessing, spawn), so they do not share the server's GIL. That process opens one
TCP connection per vehicle on 127.0.0.1 (UDP endpoints off), sends REQUEST_DATA_STREAM
(MAV_DATA_STREAM_ALL, ``--stream-rate`` Hz, default 10: SYS_STATUS, GPS_RAW_INT,
GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, BATTERY_STATUS, EXTENDED_SYS_STATE),
then drains every socket non-blockingly (selectors) and counts MAVLink 2 frames by their
length byte, without decoding them (a full pymavlink parse would make the clients the
bottleneck on a small machine). Besides those streams, each vehicle sends its HEARTBEAT
(1 Hz) and its payload: GAS, GAS_MEAN, DISTANCE_SENSOR and one ADSB_VEHICLE per other
vehicle, so the payload grows as n².

1. Real-time ladder: for each N (up to ``--max-vehicles``), speedup 1, after a short
   warm-up, ``--seconds`` wall seconds are timed: vehicle time (``server.now``) over wall
   time, ``late_ticks`` (ticks more than 0.25 s late, after which the clock lets vehicle
   time slip), frames/s the clients received, frames the server dropped because a client
   fell behind (``dropped_out``), and the CPU the server process and client process used
   (fraction of one core). Real time = ratio >= 0.98 and at most 2 late ticks; the ladder
   stops at the first N that misses it.
2. Speedup: 10 vehicles with the same clients at ``--speedup`` (default 1000): the
   speedup actually reached (vehicle time / wall time), ``--repeats`` times (it varies by
   tens of percent from run to run on a 2-core machine); the median run is reported, with
   every run's value. Stream and payload rates are on
   the vehicle clock, so the wire load scales with the speedup too.

The server has no per-tick timing hook, so everything is measured from outside: the
vehicle clock and counters are read from the server object, the wire from the clients.

    python bench/sim_capacity.py [--max-vehicles 100] [--seconds 3] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import selectors
import socket
import sys
import time
from multiprocessing.connection import Connection
from typing import Any

LADDER = (1, 5, 10, 20, 35, 50, 75, 100, 150, 200, 254)
WARMUP = 0.7
"""Wall seconds after connecting before the timed window starts."""
REAL_TIME_RATIO = 0.98
MAX_LATE_TICKS = 2


# ------------------------------------------------------------------ client process


def _count_frames(buf: bytes) -> tuple[int, bytes]:
    """Whole MAVLink 2 frames in buf, and the unfinished tail to keep."""
    i, n, size = 0, 0, len(buf)
    while True:
        j = buf.find(b"\xfd", i)
        if j < 0:
            return n, b""
        if j + 3 > size:
            return n, buf[j:]
        total = 12 + buf[j + 1] + (13 if buf[j + 2] & 1 else 0)
        if j + total > size:
            return n, buf[j:]
        n += 1
        i = j + total


def _client_main(conn: Connection) -> None:
    """Ground stations of one ladder rung at a time, driven by commands over ``conn``."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sel = selectors.DefaultSelector()
    socks: list[socket.socket] = []
    tails: dict[int, bytes] = {}
    frames = 0
    received = 0
    while True:
        while conn.poll(0):
            cmd = conn.recv()
            if cmd[0] == "connect":
                _, host, ports, rate = cmd
                mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
                for i, port in enumerate(ports):
                    s = socket.create_connection((host, port), timeout=5)
                    s.setblocking(False)
                    sysid = i + 1
                    req = mav.request_data_stream_encode(
                        sysid, 1, mavlink.MAV_DATA_STREAM_ALL, rate, 1
                    )
                    s.sendall(req.pack(mav))
                    sel.register(s, selectors.EVENT_READ, s)
                    socks.append(s)
                    tails[s.fileno()] = b""
                conn.send("ok")
            elif cmd[0] == "count":
                t = os.times()
                conn.send((frames, received, t.user + t.system))
            elif cmd[0] == "close":
                for s in socks:
                    with contextlib.suppress(KeyError):  # already gone at EOF
                        sel.unregister(s)
                    s.close()
                socks.clear()
                tails.clear()
                conn.send("ok")
            elif cmd[0] == "exit":
                return
        if not socks:
            conn.poll(0.05)
            continue
        for key, _ in sel.select(timeout=0.02):
            s = key.data
            fd = s.fileno()
            while True:
                try:
                    data = s.recv(1 << 16)
                except BlockingIOError:
                    break
                except OSError:
                    data = b""
                if not data:
                    sel.unregister(s)
                    break
                received += len(data)
                n, tails[fd] = _count_frames(tails[fd] + data)
                frames += n


# ------------------------------------------------------------------ server side


def measure(
    conn: Connection,
    mission: Any,
    n: int,
    speedup: float,
    seconds: float,
    stream_rate: int,
    payload_rate: float,
) -> dict[str, Any]:
    """One server of n vehicles with n clients: the timed window's numbers."""
    from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

    stride = 10
    plan = PortPlan(
        tcp_base=free_base(stride, n), tcp_stride=stride, udp_client_base=None, udp_server_base=None
    )
    server = MavlinkServer(
        mission,
        n_vehicles=n,
        flavour="ardupilot",
        speedup=speedup,
        physics_rate=50.0,
        ports=plan,
        payload_rate=payload_rate,
    )
    server.start()
    try:
        conn.send(("connect", plan.host, [plan.tcp(i) for i in range(n)], stream_rate))
        assert conn.recv() == "ok"
        time.sleep(WARMUP)

        def sample() -> tuple[float, float, int, int, int, float, float, int]:
            # Align to just after a tick, so the window is not off by up to one physics step.
            before, give_up = server.now, time.perf_counter() + 0.1
            while server.now == before and time.perf_counter() < give_up:
                time.sleep(0.0005)
            conn.send(("count",))
            frames, nbytes, client_cpu = conn.recv()
            dropped = sum(server.counters(i).dropped_out for i in range(n))
            return (
                time.perf_counter(),
                server.now,
                server.late_ticks,
                frames,
                nbytes,
                client_cpu,
                time.process_time(),
                dropped,
            )

        w0, v0, l0, f0, b0, c0, p0, d0 = sample()
        time.sleep(seconds)
        w1, v1, l1, f1, b1, c1, p1, d1 = sample()
        conn.send(("close",))
        assert conn.recv() == "ok"
    finally:
        server.stop()
    wall = w1 - w0
    ratio = (v1 - v0) / wall
    late = l1 - l0
    return {
        "vehicles": n,
        "speedup_asked": speedup,
        "wall_s": round(wall, 3),
        "vehicle_s": round(v1 - v0, 3),
        "ratio": round(ratio, 4),
        "speedup_reached": round(ratio, 2),
        "late_ticks": late,
        "frames_per_s": round((f1 - f0) / wall),
        "frames_per_vehicle_s": round((f1 - f0) / wall / n, 1),
        "mbytes_per_s": round((b1 - b0) / wall / 1e6, 3),
        "dropped_out": d1 - d0,
        "server_cpu": round((p1 - p0) / wall, 3),
        "client_cpu": round((c1 - c0) / wall, 3),
        "real_time": ratio * 1.0 / speedup >= REAL_TIME_RATIO and late <= MAX_LATE_TICKS,
    }


def _real_time_ladder(
    parent: Connection, mission: Any, ladder: list[int], args: argparse.Namespace
) -> list[dict[str, Any]]:
    """One row per rung at speedup 1, up to the first that misses real time."""
    rows = []
    for n in ladder:
        try:
            row = measure(
                parent, mission, n, 1.0, args.seconds, args.stream_rate, args.payload_rate
            )
        except ValueError as exc:  # the mission's area does not hold n vehicles
            print(f"sim_capacity: stopping the ladder at {n} vehicles: {exc}", file=sys.stderr)
            break
        rows.append(row)
        if not args.json:
            print(_line(row), flush=True)
        if not row["real_time"]:
            break
    return rows


def _speedup(parent: Connection, mission: Any, args: argparse.Namespace) -> dict[str, Any]:
    """10 vehicles at ``--speedup``, ``--repeats`` times: the median run, with every run's
    speedup reached."""
    runs = []
    for _ in range(args.repeats):
        runs.append(
            measure(
                parent,
                mission,
                10,
                args.speedup,
                args.seconds,
                args.stream_rate,
                args.payload_rate,
            )
        )
        if not args.json:
            print(_line(runs[-1]), flush=True)
    runs.sort(key=lambda r: r["ratio"])
    fast = dict(runs[len(runs) // 2])
    fast["speedup_reached_runs"] = [r["speedup_reached"] for r in runs]
    return fast


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--max-vehicles", type=int, default=100, help="top of the ladder")
    p.add_argument("--seconds", type=float, default=3.0, help="timed wall seconds per rung")
    p.add_argument("--stream-rate", type=int, default=10, help="REQUEST_DATA_STREAM ALL Hz")
    p.add_argument("--payload-rate", type=float, default=5.0, help="payload Hz (0: none)")
    p.add_argument("--speedup", type=float, default=1000.0, help="asked of 10 vehicles")
    p.add_argument("--repeats", type=int, default=3, help="speedup runs; the median is reported")
    p.add_argument("--mission", default="paper_gas_search", help="its area must hold the ladder")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args()

    from missions import load_mission

    mission = load_mission(args.mission)
    ladder = [n for n in LADDER if n < args.max_vehicles] + [args.max_vehicles]
    ladder = sorted(set(ladder))
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    clients = ctx.Process(target=_client_main, args=(child,), daemon=True)
    clients.start()
    t_start = time.perf_counter()
    try:
        rows = _real_time_ladder(parent, mission, ladder, args)
        fast = _speedup(parent, mission, args)
        parent.send(("exit",))
        clients.join(timeout=5)
    finally:
        if clients.is_alive():
            clients.terminate()
    held = [r["vehicles"] for r in rows if r["real_time"]]
    result = {
        "flavour": "ardupilot",
        "transport": "tcp 127.0.0.1, one client connection per vehicle",
        "physics_rate_hz": 50.0,
        "stream_rate_hz": args.stream_rate,
        "payload_rate_hz": args.payload_rate,
        "seconds_per_rung": args.seconds,
        "cpus": os.cpu_count(),
        "real_time_rule": f"ratio >= {REAL_TIME_RATIO} and late_ticks <= {MAX_LATE_TICKS}",
        "max_real_time_vehicles": max(held) if held else 0,
        "ladder": rows,
        "speedup_10_vehicles": fast,
        "total_wall_s": round(time.perf_counter() - t_start, 1),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"real time (50 Hz, full telemetry) up to {result['max_real_time_vehicles']} "
            f"vehicles; 10 vehicles reached speedup {fast['speedup_reached']} (median of "
            f"{fast['speedup_reached_runs']}) of {args.speedup:g} asked"
        )
    return 0


def _line(r: dict[str, Any]) -> str:
    return (
        f"{r['vehicles']:>4} vehicles x{r['speedup_asked']:g}: vehicle/wall {r['ratio']:>8.3f}  "
        f"late {r['late_ticks']:>3}  {r['frames_per_s']:>7} frames/s  "
        f"dropped {r['dropped_out']:>5}  cpu server {r['server_cpu']:.2f} "
        f"clients {r['client_cpu']:.2f}  {'real time' if r['real_time'] else 'BEHIND'}"
    )


if __name__ == "__main__":
    sys.exit(main())
