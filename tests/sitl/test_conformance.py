"""sim_vehicle held to the real thing: the same scripts against the ArduCopter SITL and
sim_vehicle's ArduPilot flavour, compared within stated tolerances (issue 11, item 4).

Each target runs two cold sessions of conformance_scenarios.py: the stream and parameter
session (a silent client first), and the flight program (boot, a takeoff flown with
setpoints, a velocity step and GUID_TIMEOUT, mode changes, RTL, takeoff and LAND). The
SITL's numbers were recorded once (``SITL``, the docs' table); each check compares

- sim_vehicle with the recorded SITL (runs everywhere, no SITL needed), and
- the live SITL with sim_vehicle and with its own record (where the SITL can run),

so that a change on either side shows. sim_vehicle runs with its ``arducopter-sitl``
profile (the SITL's start-up and RC) in a flat, open world at the SITL's home.

    unshare -n bash -c 'ip link set lo up && exec .venv/bin/python tests/sitl/test_conformance.py'

prints the comparison as the markdown table of docs/sim_vehicle.md.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import conformance_scenarios as cs
import pytest
import yaml
from sitlhelpers import ARDUCOPTER, ArduSitl, skip_reason

from missions import Mission, load_mission
from sim_vehicle.mavlink import free_base

SPEEDUP = 10.0
"""The SITL's; it keeps up at 10 here (``test_the_sitl_keeps_up_with_its_speedup``)."""
HOME = (36.3725, 127.3620, 60.0, 0.0)
"""The SITL's --home, and sim_vehicle's mission origin."""
OPEN_WORLD = {
    "area.origin.lat": HOME[0], "area.origin.lon": HOME[1], "area.origin.alt": HOME[2],
    "area.box.east": [-300.0, 300.0], "area.box.north": [-300.0, 300.0],
    "area.altitude.min": 0.0, "area.altitude.max": 60.0,
    "world.terrain.n_hills": 0, "world.obstacles.count": 0,
    "safety.max_speed": 12.0, "swarm.n_uavs": 1,
}  # fmt: skip
"""The SITL's world: flat, no towers, no walls near, no altitude floor, WPNAV_SPEED's limit."""


@dataclass(frozen=True)
class Runs:
    """What one target measured in its two sessions."""

    streams: cs.StreamRates
    params: cs.Parameters
    flight: cs.Flight


def run_target(url_of: Callable[[], str], speedup: float) -> Runs:
    """Both sessions, each on a cold vehicle that ``url_of()`` starts."""
    gcs = cs.Gcs(url_of(), speedup)
    try:
        streams = cs.stream_rates(gcs)
        params = cs.parameters(gcs)
    finally:
        gcs.close()
    gcs = cs.Gcs(url_of(), speedup)
    try:
        flight = cs.flight(gcs)
    finally:
        gcs.close()
    return Runs(streams, params, flight)


# --------------------------------------------------------------------- the targets


def conformance_mission() -> Mission:
    return load_mission("quick", OPEN_WORLD)


class SimTargets:
    """sim_vehicle servers, one cold one per session, ArduPilot flavour, SITL profile.

    Each is a ``sim-vehicle`` process of its own, as each SITL is: served from this one,
    the simulator's physics and the ground station shared one interpreter, and on a busy
    host a setpoint came up to 2 vehicle seconds late at speedup 10 (the velocity step's
    speeds read 0 where the SITL's were 0.55-1.55 m/s)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[subprocess.Popen[str]] = []
        self.mission_file = workdir / "conformance.yaml"
        self.mission_file.write_text(yaml.safe_dump(conformance_mission().model_dump(mode="json")))

    def start(self) -> str:
        self.stop()  # one cold vehicle at a time
        base = free_base(10, 1)
        args = ["--mission", str(self.mission_file), "-n", "1", "--flavour", "ardupilot"]
        args += ["--speedup", str(SPEEDUP), "--base-port", str(base), "--udp-port", "off"]
        args += ["--udp-server-port", "off", "--payload-rate", "0"]  # the SITL has no payload
        args += ["--profile", "arducopter-sitl"]
        proc = subprocess.Popen(
            [sys.executable, "-m", "sim_vehicle", *args], stdout=subprocess.PIPE, text=True
        )
        self.procs.append(proc)
        assert proc.stdout is not None
        banner = proc.stdout.readline()  # printed once it serves
        assert banner.startswith("sim-vehicle: 1 ardupilot"), banner
        return f"tcp:127.0.0.1:{base}"

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


class SitlTargets:
    """Real SITLs, one cold one per session (its first client is the scenario)."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.sitls: list[ArduSitl] = []

    def start(self) -> str:
        self.stop()  # one at a time: each one listens on the same ports (-I0)
        sitl = ArduSitl(self.workdir / f"sitl{len(self.sitls)}", speedup=SPEEDUP, home=HOME)
        self.sitls.append(sitl.start())
        return sitl.url(0)

    def stop(self) -> None:
        for sitl in self.sitls:
            sitl.stop()


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    targets = SimTargets(tmp_path_factory.mktemp("sim_vehicle"))
    try:
        yield run_target(targets.start, SPEEDUP)
    finally:
        targets.stop()


@pytest.fixture(scope="module")
def sitl(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    why_not = skip_reason()
    if why_not is not None:
        pytest.skip(why_not)
    targets = SitlTargets(tmp_path_factory.mktemp("conformance"))
    try:
        runs = run_target(targets.start, SPEEDUP)
    finally:
        # Stopped once its runs are recorded: the speedup tests below start their own SITL
        # on the same ports, and found this one still listening there when the module ran
        # as a whole (it never accepted their ARM).
        targets.stop()
    yield runs


# --------------------------------------------------------------------- the checks


@dataclass(frozen=True)
class Check:
    """One behaviour compared: how to read it from a target's runs, what the SITL gave
    (recorded), and how far sim_vehicle may be from it (absolute; 0 for exact)."""

    name: str
    read: Callable[[Runs], Any]
    sitl: Any
    tolerance: float = 0.0
    unit: str = ""

    def within(self, value: Any, reference: Any) -> bool:
        if isinstance(reference, float) and not isinstance(value, bool):
            if math.isnan(reference):
                return math.isnan(value)
            return abs(float(value) - reference) <= self.tolerance + 1e-9
        return bool(value == reference)


def _rel(value: float, share: float) -> float:
    return round(abs(value) * share, 3)


def at(path: str) -> Callable[[Runs], Any]:
    """A reader of one measured number by its path: ``flight.step.speed_at[1]``."""

    def read(runs: Runs) -> Any:
        value: Any = runs
        for part in path.split("."):
            name, _, index = part.partition("[")
            value = getattr(value, name)
            if index:
                value = value[int(index.rstrip("]"))]
        return value

    return read


def _param(name: str) -> Callable[[Runs], Any]:
    def read(runs: Runs) -> Any:
        got = runs.params.read[name]
        return None if got is None else (got.value, got.type)

    return read


def _rate(which: str, kind: str) -> Callable[[Runs], float]:
    """A message rate after the stream requests (``requested``) or the changes."""

    def read(runs: Runs) -> float:
        rates: dict[str, float] = getattr(runs.streams, which)
        return rates[kind]

    return read


def _disarm_delay(which: str) -> Callable[[Runs], float]:
    def read(runs: Runs) -> float:
        landing: cs.Landing = getattr(runs.flight, which)
        return landing.disarmed_s - landing.touchdown_s

    return read


def _rtl_end(runs: Runs) -> tuple[bool, int | None]:
    return runs.flight.rtl.away_end < 0.5, runs.flight.rtl.mode_end


def _land_end(runs: Runs) -> tuple[bool, int | None]:
    land = runs.flight.land
    return abs(land.away_end - land.away_start) < 0.3, land.mode_end


# The SITL's numbers: ArduCopter V4.7.0-dev (../shared/sitl), speedup 10, 2026-12-15,
# recorded with the command in the module docstring; vehicle seconds since boot.
CHECKS = (
    # 1. boot timeline: streams asked at once, the pre-arm bit waited for in STABILIZE,
    # then GUIDED and ARM every second until accepted.
    Check("boot: first GLOBAL_POSITION_INT", at("flight.boot.first_position"), 2.52, 0.5, "s"),
    Check(
        "boot: 25 or more of them at lat = lon = 0",
        lambda r: r.flight.boot.zero_positions >= 25,
        True,
    ),
    Check("boot: first with lat, lon != 0", at("flight.boot.first_fix_position"), 10.02, 0.5, "s"),
    Check("boot: HOME_POSITION", at("flight.boot.home"), 20.03, 0.5, "s"),
    Check("boot: pre-arm bit (STABILIZE)", at("flight.boot.prearm_bit"), 23.52, 0.6, "s"),
    Check("boot: pre-arm bit 1 s into GUIDED", at("flight.boot.prearm_bit_after_guided"), False),
    Check("boot: ARM results before", at("flight.boot.refusals"), {4}),
    Check(
        "boot: their STATUSTEXTs",
        at("flight.boot.refusal_texts"),
        {"Arm: Need Position Estimate", "PreArm: Need Position Estimate"},
    ),
    Check("boot: first ARM accepted (GUIDED)", at("flight.boot.armed_at"), 41.65, 1.0, "s"),
    Check(
        "boot: first LOCAL_POSITION_NED", at("flight.boot.first_local_position"), 41.77, 0.6, "s"
    ),
    # 2. streams: 25 s silent, then asked for
    Check("unasked: HEARTBEAT", lambda r: r.streams.unasked["HEARTBEAT"], 1.04, 0.1, "Hz"),
    Check("unasked: TIMESYNC", lambda r: r.streams.unasked.get("TIMESYNC", 0.0), 0.08, 0.01, "Hz"),
    Check(
        "unasked: every type",
        lambda r: sorted(r.streams.unasked),
        sorted(["HEARTBEAT", "TIMESYNC", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"]),
    ),
    Check(
        "unasked: HOME_POSITION once, at",
        lambda r: r.streams.unasked_once.get("HOME_POSITION", math.nan),
        20.07,
        0.5,
        "s",
    ),
    *(
        Check(f"asked: {kind}", _rate("requested", kind), hz, _rel(hz, 0.1), "Hz")
        for kind, hz in (
            ("SYS_STATUS", 2.0),
            ("GPS_RAW_INT", 2.0),
            ("GLOBAL_POSITION_INT", 5.0),
            ("ATTITUDE", 10.0),
        )
    ),
    *(
        Check(f"changed: {kind}", _rate("changed", kind), hz, _rel(hz, 0.1), "Hz")
        for kind, hz in (
            ("SYS_STATUS", 0.0),
            ("GPS_RAW_INT", 0.0),
            ("GLOBAL_POSITION_INT", 2.0),
            ("ATTITUDE", 0.0),
        )
    ),
    Check("SET_MESSAGE_INTERVAL results", at("streams.interval_results"), (0, 0, 0)),
    # 6. parameters: (value, MAV_PARAM_TYPE), None for no answer
    *(
        Check(f"param {name}", _param(name), value)
        for name, value in (
            ("MAV_SYSID", (1.0, 4)),
            ("MAV_GCS_SYSID", (255.0, 4)),
            ("GUID_TIMEOUT", (3.0, 9)),
            ("WPNAV_SPEED", (1000.0, 9)),
            ("LAND_SPEED", (50.0, 4)),
            ("MAV1_POSITION", (5.0, 4)),
            ("FENCE_ENABLE", (0.0, 2)),
            ("SYSID_THISMAV", None),
            ("SR0_POSITION", None),
        )
    ),
    Check("PARAM_SET GUID_TIMEOUT 5: echo", at("params.set_echo"), cs.ParamValue(5.0, 9)),
    Check("... read back", at("params.read_back"), cs.ParamValue(5.0, 9)),
    Check("PARAM_SET of an unknown name", at("params.unknown_set"), None),
    Check("PARAM_REQUEST_READ of it", at("params.unknown_read"), None),
    Check("MAV1_POSITION 1, interval 0: rate", at("params.stream_set_rate"), 1.0, 0.2, "Hz"),
    # 3. GUIDED velocity
    Check(
        "takeoff + (2, 1) m/s: north in 4 s",
        at("flight.takeoff_with_setpoints.moved_north"),
        6.29,
        _rel(6.29, 0.1),
        "m",
    ),
    Check(
        "takeoff + (2, 1) m/s: east in 4 s",
        at("flight.takeoff_with_setpoints.moved_east"),
        3.13,
        _rel(3.13, 0.1),
        "m",
    ),
    Check(
        "takeoff + (2, 1) m/s: height then",
        at("flight.takeoff_with_setpoints.up_at_start"),
        2.07,
        0.2,
        "m",
    ),
    Check(
        "takeoff + (2, 1) m/s: height 4 s on",
        at("flight.takeoff_with_setpoints.up_at_end"),
        3.86,
        0.5,
        "m",
    ),
    Check("step 2 m/s: north in 10 s", at("flight.step.moved_10s"), 18.38, _rel(18.38, 0.03), "m"),
    *(
        Check(f"step 2 m/s: speed at {dt} s", at(f"flight.step.speed_at[{i}]"), v, 0.2, "m/s")
        for i, (dt, v) in enumerate(((0.5, 0.55), (1.0, 1.55), (1.5, 1.82), (2.0, 1.89)))
    ),
    Check("GUID_TIMEOUT: speed kept for", at("flight.step.kept_s"), 3.45, 0.3, "s"),
    Check("GUID_TIMEOUT: flown on", at("flight.step.moved_after"), 7.36, 0.6, "m"),
    Check("GUID_TIMEOUT: then mode", at("flight.step.mode_after"), 4),
    Check("GUID_TIMEOUT: then armed", at("flight.step.armed_after"), True),
    # 5. mode changes by a ground station
    Check("LOITER (no RC): climb", at("flight.modes.loiter_climb"), -2.08, 0.3, "m/s"),
    Check(
        "LOITER (RC 1500 from 255): climb", at("flight.modes.loiter_rc_climb"), -0.08, 0.2, "m/s"
    ),
    Check("SET_MODE GUIDED: COMMAND_ACK", at("flight.modes.set_mode_ack"), None),
    Check("SET_MODE GUIDED: mode", at("flight.modes.set_mode_mode"), 4),
    Check("DO_SET_MODE BRAKE", at("flight.modes.brake_result"), 0),
    *(
        Check(
            f"BRAKE from 2 m/s: speed at {dt} s",
            at(f"flight.modes.brake_speed_at[{i}]"),
            v,
            0.25,
            "m/s",
        )
        for i, (dt, v) in enumerate(((0.5, 1.55), (1.0, 1.05), (2.0, 0.51)))
    ),
    Check("BRAKE from 2 m/s: distance", at("flight.modes.brake_distance"), 2.95, 0.5, "m"),
    Check("DO_SET_MODE 99", at("flight.modes.unknown_result"), 4),
    Check("DO_SET_MODE without the custom flag", at("flight.modes.no_custom_flag_result"), 2),
    # 4. RTL, takeoff, LAND
    Check("RTL: highest", at("flight.rtl.up_max"), 15.01, 0.3, "m"),
    Check("RTL: over home after", at("flight.rtl.home_s"), 15.0, 2.0, "s"),
    Check("RTL: touchdown after", at("flight.rtl.touchdown_s"), 47.2, 3.0, "s"),
    Check("RTL: last 3 m at", at("flight.rtl.descent_rate"), 0.5, 0.05, "m/s"),
    Check("RTL: disarmed after touchdown", _disarm_delay("rtl"), 2.37, 1.0, "s"),
    Check("RTL: at home, in RTL", _rtl_end, (True, 6)),
    Check("takeoff 5 m: lift-off after", at("flight.takeoff.lift_off_s"), 4.04, 0.5, "s"),
    Check("takeoff 5 m: 95 % after", at("flight.takeoff.reach_s"), 7.52, 1.0, "s"),
    Check("takeoff 5 m: fastest climb", at("flight.takeoff.max_climb"), 1.82, 0.3, "m/s"),
    Check("takeoff 5 m: height held", at("flight.takeoff.up_settled"), 4.96, 0.3, "m"),
    Check("LAND: last 3 m at", at("flight.land.descent_rate"), 0.5, 0.05, "m/s"),
    Check("LAND: touchdown after", at("flight.land.touchdown_s"), 10.18, 1.0, "s"),
    Check("LAND: disarmed after touchdown", _disarm_delay("land"), 3.15, 1.0, "s"),
    Check("LAND: where it was, in LAND", _land_end, (True, 9)),
)
IDS = [c.name for c in CHECKS]


@pytest.mark.parametrize("check", CHECKS, ids=IDS)
def test_sim_vehicle_behaves_as_the_recorded_sitl(sim: Runs, check: Check) -> None:
    value = check.read(sim)

    assert check.within(value, check.sitl), f"sim_vehicle {value!r}, SITL {check.sitl!r}"


@pytest.mark.slow  # the live SITL run: 25 s (the recorded comparison stays in)
@pytest.mark.parametrize("check", CHECKS, ids=IDS)
def test_sim_vehicle_behaves_as_the_live_sitl(sim: Runs, sitl: Runs, check: Check) -> None:
    ours, theirs = check.read(sim), check.read(sitl)

    assert check.within(ours, theirs), f"sim_vehicle {ours!r}, SITL {theirs!r}"


@pytest.mark.slow  # the live SITL run: 25 s (the recorded comparison stays in)
@pytest.mark.parametrize("check", CHECKS, ids=IDS)
def test_the_live_sitl_behaves_as_recorded(sitl: Runs, check: Check) -> None:
    value = check.read(sitl)

    assert check.within(value, check.sitl), f"SITL now {value!r}, recorded {check.sitl!r}"


@pytest.mark.slow
def test_the_sitl_keeps_up_with_its_speedup(sitl: Runs) -> None:
    ratio = sitl.flight.vehicle_s / sitl.flight.wall_s

    assert ratio == pytest.approx(SPEEDUP, rel=0.1)


@pytest.mark.slow
@pytest.mark.parametrize("speedup", [5.0, 20.0])
def test_the_sitl_boots_the_same_at_another_speedup(speedup: float, tmp_path: Path) -> None:
    # The boot timeline is in vehicle time: it must not depend on the speedup (MAVLINK_NOTES
    # found the same at 1 and 3), else the recorded numbers would hold at 10 only.
    why_not = skip_reason()
    if why_not is not None:
        pytest.skip(why_not)
    with ArduSitl(tmp_path, speedup=speedup, home=HOME) as sitl:
        gcs = cs.Gcs(sitl.url(0), speedup)
        wall = time.monotonic()
        boot = cs.boot_timeline(gcs)
        ratio = gcs.now / (time.monotonic() - wall)
        gcs.close()

    assert ratio == pytest.approx(speedup, rel=0.15)
    assert boot.home == pytest.approx(20.03, abs=0.5)
    assert boot.prearm_bit == pytest.approx(23.52, abs=0.6)
    assert boot.armed_at == pytest.approx(41.65, abs=1.0)
    assert boot.refusals == {4}


# --------------------------------------------------------------------- the report


def markdown(sitl: Runs | None, sim: Runs) -> str:
    """The comparison as docs/sim_vehicle.md's table (SITL: live if given, else recorded)."""

    def show(value: Any, unit: str) -> str:
        if isinstance(value, float):
            return f"{value:.2f} {unit}".strip()
        if isinstance(value, (set, frozenset)):
            return ", ".join(f"`{v}`" for v in sorted(value))
        if isinstance(value, cs.ParamValue):
            value = (value.value, value.type)
        parameter = isinstance(value, tuple) and len(value) == 2  # value, MAV_PARAM_TYPE
        if parameter and isinstance(value[0], float) and isinstance(value[1], int):
            return f"{value[0]:g} (type {value[1]})"
        return "none" if value is None else f"`{value}`"

    lines = [
        "| Behaviour | SITL | sim_vehicle | Tolerance | Within |",
        "|---|---|---|---|---|",
    ]
    for check in CHECKS:
        theirs = check.sitl if sitl is None else check.read(sitl)
        ours = check.read(sim)
        tolerance = f"± {check.tolerance:g} {check.unit}".strip() if check.tolerance else "equal"
        ok = "yes" if check.within(ours, theirs) else "**no**"
        lines.append(
            f"| {check.name} | {show(theirs, check.unit)} | {show(ours, check.unit)} "
            f"| {tolerance} | {ok} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sim_targets = SimTargets(Path(tempfile.mkdtemp()))
    try:
        ours = run_target(sim_targets.start, SPEEDUP)
    finally:
        sim_targets.stop()
    theirs = None
    if ARDUCOPTER.exists():  # run this in a private network namespace (module docstring)
        with tempfile.TemporaryDirectory() as workdir:
            sitl_targets = SitlTargets(Path(workdir))
            try:
                theirs = run_target(sitl_targets.start, SPEEDUP)
            finally:
                sitl_targets.stop()
    print(markdown(theirs, ours))
