"""Three real ArduCopter SITLs fly as a swarm: three cold autopilots, three companions.

Each SITL is its own instance (``-I 0..2``, ``--sysid 1..3``) with its home where the
mission puts a swarm member, and each companion is its own ``companion fly`` process on its
own SITL's SERIAL0 (its first client). The autopilots know nothing of each other, so the
companions share their positions (``--swarm-listen``/``--swarm-peer``, ADSB_VEHICLE on UDP)
and the separation rule keeps them apart. Truth: each SITL's own dataflash track for the
arrival and a ground station on each SITL's SERIAL1, recording GLOBAL_POSITION_INT on one
wall clock, for the distances between the vehicles.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from sitlhelpers import (
    CHECKPOINT,
    COMPANION,
    MISSION,
    ORIGIN,
    RULES,
    SOURCE_ENU,
    SOURCE_SET,
    ArduSitl,
    track_enu,
)

HOMES_EN = ((-6.0, 4.0), (0.0, 10.0), (-10.0, -6.0))
"""Start points: each over 15 m (swarm.min_source_distance) from the source, 8.5 m or more
apart."""
SWARM_PORT = 15500
SPEEDUP = 5.0


class GroundStation:
    """A GCS on one SITL's SERIAL1 that records (wall time, ENU position) at 10 Hz."""

    def __init__(self, sitl: ArduSitl) -> None:
        from pymavlink import mavutil

        end = time.monotonic() + 60.0
        while True:
            try:
                self.conn = mavutil.mavlink_connection(
                    sitl.url(1), source_system=255, autoreconnect=False
                )
                break
            except OSError:
                assert time.monotonic() < end, f"SERIAL1 of SITL {sitl.instance} never opened"
                time.sleep(0.2)
        self.sysid = sitl.sysid
        self.track: list[tuple[float, float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        asked = 0.0
        while not self._stop.is_set():
            if time.monotonic() - asked > 2.0:  # until it streams, and after a reboot
                # POSITION at 10 Hz, to this SITL's own system id
                self.conn.mav.request_data_stream_send(self.sysid, 1, 6, 10, 1)
                asked = time.monotonic() if not self.track else float("inf")
            msg = self.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
            if msg is None or (msg.lat == 0 and msg.lon == 0):
                continue
            e, n, _ = pymap3d.geodetic2enu(msg.lat * 1e-7, msg.lon * 1e-7, ORIGIN[2], *ORIGIN)
            self.track.append((time.monotonic(), float(e), float(n), msg.relative_alt * 1e-3))

    def close(self) -> np.ndarray:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()
        return np.array(self.track).reshape(-1, 4)


def closest_approach(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two (t, e, n, up) tracks on their common wall times, while
    both are in the air (above 1 m)."""
    t0, t1 = max(a[0, 0], b[0, 0]), min(a[-1, 0], b[-1, 0])
    t = np.arange(t0, t1, 0.02)
    pa = np.column_stack([np.interp(t, a[:, 0], a[:, i]) for i in (1, 2, 3)])
    pb = np.column_stack([np.interp(t, b[:, 0], b[:, i]) for i in (1, 2, 3)])
    flying = (pa[:, 2] > 1.0) & (pb[:, 2] > 1.0)
    assert flying.any()
    d = np.linalg.norm(pa - pb, axis=1)
    d[~flying] = np.inf
    i = int(np.argmin(d))
    print(f"closest {d[i]:.2f} m at wall {t[i] - t0:.1f} s: {pa[i].round(2)} {pb[i].round(2)}")
    return float(d[i])


@pytest.mark.slow  # 25-28 s; the default run flies one cold SITL and swarms on sim_vehicle
def test_three_cold_sitls_fly_as_a_swarm_to_the_source_without_colliding(
    sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    vehicles = []
    for i, (east, north) in enumerate(HOMES_EN):
        lat, lon, _ = pymap3d.enu2geodetic(east, north, 0.0, *ORIGIN)
        home = (float(lat), float(lon), ORIGIN[2], 0.0)
        vehicles.append(sitls(instance=i, sysid=i + 1, speedup=SPEEDUP, home=home))
    procs = []
    for i, sitl in enumerate(vehicles):
        peers = [
            arg
            for j in range(len(vehicles))
            if j != i
            for arg in ("--swarm-peer", f"udpout:127.0.0.1:{SWARM_PORT + j}")
        ]
        out = tmp_path / f"uav{i + 1}"
        out.mkdir()
        cmd = [
            COMPANION, "fly", "--connect", sitl.url(), "--mission", "quick",
            "--model", str(CHECKPOINT), "--gas", "virtual", "--set", SOURCE_SET, *RULES,
            "--time-limit", "90", "--swarm-listen", f"udpin:127.0.0.1:{SWARM_PORT + i}",
            *peers, "--summary", str(out / "summary.json"), "--log", str(out / "flight.jsonl"),
        ]  # fmt: skip
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
    stations = [GroundStation(sitl) for sitl in vehicles]
    try:
        outputs = [p.communicate(timeout=240)[0].decode(errors="replace") for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        tracks = [gcs.close() for gcs in stations]
        for sitl in vehicles:
            sitl.stop()

    for i, (proc, output) in enumerate(zip(procs, outputs, strict=True)):
        assert proc.returncode == 0, f"uav{i + 1}:\n{output[-3000:]}"
    for i in range(len(vehicles)):  # every companion heard both others
        summary = json.loads((tmp_path / f"uav{i + 1}" / "summary.json").read_text())
        assert summary["swarm"]["peers_heard"] == 2, summary["swarm"]
    source = np.array(SOURCE_ENU)
    for i, sitl in enumerate(vehicles):
        own = track_enu(sitl, ORIGIN)
        closest = float(np.min(np.linalg.norm(own[:, 1:4] - source, axis=1)))
        assert closest <= MISSION.episode.success_threshold, (i + 1, closest)
        assert own[-1, 3] < 0.5, f"uav{i + 1} did not land"
    gaps = [closest_approach(tracks[i], tracks[j]) for i in range(3) for j in range(i + 1, 3)]
    assert min(gaps) > 2 * MISSION.swarm.uav_radius, gaps


@pytest.mark.parametrize("sysid", [0, 256])
def test_a_swarm_link_needs_a_mavlink_system_id(sysid: int) -> None:
    from companion.onboard.swarm_link import SwarmLink
    from swarm_common.geodesy import GeodeticFrame

    with pytest.raises(ValueError, match="system_id"):
        SwarmLink("udpin:127.0.0.1:15599", [], GeodeticFrame(*ORIGIN), sysid)
