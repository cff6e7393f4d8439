"""The real ArduCopter SITL (../shared/sitl/arducopter) as a test fixture.

``ArduSitl`` starts one SITL process (instance ``-I N``, ``--sysid``) in its own working
directory (eeprom.bin, logs/), waits until its SERIAL0 TCP server listens *without*
connecting to it (the SITL starts its clock when the first client connects, so whoever
connects first really is its first client: a cold start), and stops it with SIGTERM, then
SIGKILL. Its dataflash log (``logs/*.BIN``) is read with pymavlink's DFReader: every GUIDED
setpoint it accepted is a GUIP record, the ground truth for setpoint rate and gaps.

The SITL binds 0.0.0.0, so it runs only while the session is in its private network
namespace (tests/conftest.py); elsewhere the tests skip with the reason.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from missions import load_mission

REPO = Path(__file__).resolve().parents[2]
SITL_DIR = REPO.parent / "shared" / "sitl"
ARDUCOPTER = SITL_DIR / "arducopter"
DEFAULTS = SITL_DIR / "copter.parm"

# What the companion flights on the SITL share.
COMPANION = str(Path(sys.executable).parent / "companion")
CHECKPOINT = REPO / "tests" / "data" / "quick_frl_rules.safetensors"
SOURCE_ENU = (12.0, -8.0, 12.0)
"""A source at a known place: east, north, height (the virtual gas sensor's datum)."""
SOURCE_SET = (
    f"world.sources=[{{position: [{SOURCE_ENU[0]}, {SOURCE_ENU[1]}], height: {SOURCE_ENU[2]}}}]"
)
RULES = ("--set", "safety.separation_rule=true", "--set", "safety.obstacle_rule=true")
MISSION = load_mission("quick")
ORIGIN = (MISSION.area.origin.lat, MISSION.area.origin.lon, MISSION.area.origin.alt)
"""The quick mission's geodetic origin: the SITLs' home (and the ENU frame's origin)."""


def skip_reason() -> str | None:
    """Why the SITL cannot run in this session, or None."""
    if not ARDUCOPTER.exists():
        return f"no ArduCopter SITL at {ARDUCOPTER}"
    if not os.access(ARDUCOPTER, os.X_OK):
        return f"{ARDUCOPTER} is not executable"
    why_not = os.environ.get("FRL_TEST_NETNS_WHY_NOT", "tests/conftest.py did not run")
    if why_not:
        return f"the SITL binds 0.0.0.0 and runs only in a private network namespace: {why_not}"
    return None


def _listening(port: int) -> bool:
    """A TCP socket listens on ``port`` (read from /proc, so nothing connects to it)."""
    want = f":{port:04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[1].endswith(want) and fields[3] == "0A":  # 0A = LISTEN
                return True
    return False


@dataclass(frozen=True)
class GuidedSetpoint:
    """One GUIP record: a GUIDED target the SITL accepted."""

    time_s: float
    """Vehicle seconds since boot."""
    vel_ned: np.ndarray
    """(3,) m/s, NED."""


class ArduSitl:
    """One real ArduCopter SITL process on loopback ports 5760 + 10 * instance."""

    def __init__(
        self,
        workdir: Path,
        *,
        instance: int = 0,
        sysid: int = 1,
        speedup: float = 5.0,
        home: tuple[float, float, float, float] = (36.3725, 127.3620, 60.0, 0.0),
        params: dict[str, float] | None = None,
    ) -> None:
        self.workdir = Path(workdir)
        self.instance = instance
        self.sysid = sysid
        self.speedup = speedup
        self.home = home
        self.params = dict(params or {})
        self._proc: subprocess.Popen[bytes] | None = None

    # -- ports ------------------------------------------------------------------------

    def port(self, serial: int = 0) -> int:
        """TCP port of SERIAL0 (5760), SERIAL1 (5762) or SERIAL2 (5763), plus 10 N."""
        return {0: 5760, 1: 5762, 2: 5763}[serial] + 10 * self.instance

    def url(self, serial: int = 0) -> str:
        """pymavlink URL of a serial port."""
        return f"tcp:127.0.0.1:{self.port(serial)}"

    def wait_listening(self, serial: int, timeout: float = 60.0) -> None:
        """Wait until a serial port listens. SERIAL1 and SERIAL2 open only once SERIAL0's
        first client has connected and the boot goes on."""
        end = time.monotonic() + timeout
        while not _listening(self.port(serial)):
            if time.monotonic() > end:
                raise RuntimeError(
                    f"SITL -I{self.instance}: port {self.port(serial)} never listened"
                )
            time.sleep(0.05)

    def mavsdk_url(self, serial: int = 0) -> str:
        return f"tcpout://127.0.0.1:{self.port(serial)}"

    # -- lifecycle --------------------------------------------------------------------

    def start(self, timeout: float = 20.0) -> ArduSitl:
        """Start the process; returns once SERIAL0 listens (nobody has connected)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        defaults = str(DEFAULTS)
        if self.params:
            extra = self.workdir / "test.parm"
            extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()))
            defaults += f",{extra}"
        lat, lon, alt, yaw = self.home
        cmd = [
            str(ARDUCOPTER),
            "--model",
            "+",
            "--speedup",
            f"{self.speedup:g}",
            "--defaults",
            defaults,
            f"-I{self.instance}",
            "--sysid",
            str(self.sysid),
            "--home",
            f"{lat},{lon},{alt},{yaw}",
            "-w",
        ]
        self._out = (self.workdir / "sitl.out").open("wb")
        self._proc = subprocess.Popen(
            cmd, cwd=self.workdir, stdout=self._out, stderr=subprocess.STDOUT
        )
        end = time.monotonic() + timeout
        while not _listening(self.port(0)):
            if self._proc.poll() is not None:
                raise RuntimeError(
                    f"SITL -I{self.instance} exited with {self._proc.returncode}: "
                    f"{(self.workdir / 'sitl.out').read_text(errors='replace')[-500:]}"
                )
            if time.monotonic() > end:
                self.stop()
                raise RuntimeError(f"SITL -I{self.instance}: port {self.port(0)} never listened")
            time.sleep(0.05)
        return self

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 5 s; the dataflash log is complete after this."""
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        self._out.close()
        self._proc = None

    def __enter__(self) -> ArduSitl:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the SITL's own record --------------------------------------------------------

    def logs(self) -> list[Path]:
        """Dataflash logs, oldest first."""
        return sorted((self.workdir / "logs").glob("*.BIN"), key=lambda p: p.stat().st_mtime)

    def records(self, kind: str) -> Iterator[Any]:
        """Every dataflash record of one type (GUIP, POS, MODE, ...), oldest log first."""
        from pymavlink import DFReader

        for path in self.logs():
            log = DFReader.DFReader_binary(str(path), zero_time_base=True)
            while (msg := log.recv_match(type=kind)) is not None:
                yield msg

    def guided_setpoints(self) -> list[GuidedSetpoint]:
        """Every GUIP record: the setpoints the autopilot took."""
        return [
            GuidedSetpoint(
                time_s=msg.TimeUS * 1e-6,
                vel_ned=np.array([msg.vX, msg.vY, msg.vZ], dtype=np.float64),
            )
            for msg in self.records("GUIP")
        ]


def track_enu(sitl: ArduSitl, origin: tuple[float, float, float]) -> np.ndarray:
    """(n, 4) of the SITL's own POS records: vehicle seconds, then east, north, height above
    home (m) in the local frame around ``origin`` (lat, lon, alt)."""
    import pymap3d

    rows = [
        (msg.TimeUS * 1e-6, msg.Lat, msg.Lng, msg.RelHomeAlt)
        for msg in sitl.records("POS")
        if (msg.Lat, msg.Lng) != (0, 0)
    ]
    if not rows:
        return np.zeros((0, 4))
    t, lat, lon, rel = (np.array(c) for c in zip(*rows, strict=True))
    e, n, _ = pymap3d.geodetic2enu(lat, lon, origin[2], *origin)
    return np.column_stack([t, e, n, rel])


def mode_changes(sitl: ArduSitl) -> list[tuple[float, int]]:
    """(vehicle seconds, mode number) of every MODE record."""
    return [(msg.TimeUS * 1e-6, int(msg.ModeNum)) for msg in sitl.records("MODE")]
