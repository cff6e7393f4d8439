"""Scripted ground-station scenarios, run alike against the real ArduCopter SITL and sim_vehicle.

Each scenario is a plain function of a ``Gcs`` (a pymavlink ground station that keeps the
vehicle's clock) and returns what it measured as numbers in a frozen dataclass; nothing in
it knows which target it talks to. Times are vehicle seconds since boot (``time_boot_ms``),
so a script gives the same numbers at any speedup. The comparisons and their tolerances are
in test_conformance.py; the measured numbers in docs/sim_vehicle.md ("Conformance with
ArduCopter SITL").
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: talk MAVLink 2 at once
import itertools

from conformance_gcs import (  # the ground station and its constants, re-exported
    GUIDED,
    LOITER,
    PREARM,
    RTL,
    SETPOINT_PERIOD,
    Gcs,
    NoAnswer,
)
from pymavlink.dialects.v20 import ardupilotmega as mav

# ------------------------------------------------------------------ 1. boot timeline


@dataclass(frozen=True)
class ArmTry:
    """One ARM_DISARM(1) during the boot: when, its MAV_RESULT, the texts that followed."""

    time_s: float
    result: int
    texts: tuple[str, ...]


@dataclass(frozen=True)
class BootTimeline:
    """When a cold vehicle became usable, vehicle seconds since boot (NaN: never seen)."""

    first_position: float
    """First GLOBAL_POSITION_INT."""
    first_fix_position: float
    """First GLOBAL_POSITION_INT with lat, lon != 0."""
    zero_positions: int
    """GLOBAL_POSITION_INTs at lat = lon = 0 before that."""
    home: float
    """First HOME_POSITION."""
    prearm_bit: float
    """First SYS_STATUS with the pre-arm bit, in the boot mode (STABILIZE)."""
    prearm_bit_after_guided: bool
    """The pre-arm bit was still set one vehicle second after switching to GUIDED."""
    guided_at: float
    """When the scenario switched to GUIDED (once the pre-arm bit was set)."""
    guided_result: int
    tries: tuple[ArmTry, ...]
    """Every ARM tried (every second from ``guided_at``), the accepted one last."""
    first_local_position: float
    """First LOCAL_POSITION_NED."""
    refusal_texts: frozenset[str]
    """Every ``Arm: `` and ``PreArm: `` STATUSTEXT from the switch to GUIDED on."""

    @property
    def armed_at(self) -> float:
        return self.tries[-1].time_s

    @property
    def refusals(self) -> set[int]:
        return {t.result for t in self.tries[:-1]}


def boot_timeline(gcs: Gcs, limit_s: float = 80.0) -> BootTimeline:
    """A companion's cold start: ask for every stream at 4 Hz at once, wait in the boot
    mode for the pre-arm bit, switch to GUIDED, then try ARM every vehicle second until it
    is accepted (and disarm again)."""
    seen: dict[str, float] = {}
    zero = [0]
    prearm_after: list[bool] = []

    def watch(now: float, msg: Any) -> None:
        kind = msg.get_type()
        seen.setdefault(kind, now)
        if kind == "GLOBAL_POSITION_INT":
            if msg.lat != 0 or msg.lon != 0:
                seen.setdefault("fix_position", now)
            elif "fix_position" not in seen:
                zero[0] += 1
        if kind == "SYS_STATUS" and msg.onboard_control_sensors_health & PREARM:
            seen.setdefault("prearm", now)
        if (
            kind == "SYS_STATUS"
            and "guided" in seen
            and now >= seen["guided"] + 1.0
            and not prearm_after
        ):
            prearm_after.append(bool(msg.onboard_control_sensors_health & PREARM))

    gcs.watchers.append(watch)
    gcs.request_streams(mav.MAV_DATA_STREAM_ALL, 4)
    gcs.run_until("the pre-arm bit", lambda: "prearm" in seen, limit_s)
    guided_at = gcs.now
    seen["guided"] = guided_at
    texts_from = len(gcs.texts)
    guided_result = gcs.set_mode(GUIDED)
    tries: list[ArmTry] = []
    while True:
        start = gcs.now
        if start > limit_s:
            raise NoAnswer(f"ARM never accepted within {limit_s:g} vehicle s")
        texts_before = len(gcs.texts)
        result = gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        gcs.run_for(max(0.0, start + 1.0 - gcs.now))
        texts = tuple(t for _, t in gcs.texts[texts_before:] if t.startswith(("Arm", "PreArm")))
        tries.append(ArmTry(start, result, texts))
        if result == mav.MAV_RESULT_ACCEPTED:
            break
    refusal_texts = frozenset(
        text for _, text in gcs.texts[texts_from:] if text.startswith(("Arm: ", "PreArm: "))
    )
    gcs.run_until("a LOCAL_POSITION_NED", lambda: "LOCAL_POSITION_NED" in seen, 5.0)
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    gcs.watchers.remove(watch)
    nan = math.nan
    return BootTimeline(
        first_position=seen.get("GLOBAL_POSITION_INT", nan),
        first_fix_position=seen.get("fix_position", nan),
        zero_positions=zero[0],
        home=seen.get("HOME_POSITION", nan),
        prearm_bit=seen["prearm"],
        prearm_bit_after_guided=bool(prearm_after and prearm_after[0]),
        guided_at=guided_at,
        guided_result=guided_result,
        tries=tuple(tries),
        first_local_position=seen.get("LOCAL_POSITION_NED", nan),
        refusal_texts=refusal_texts,
    )


# ------------------------------------------------------------------ 2. stream rates


@dataclass(frozen=True)
class StreamRates:
    """Messages per vehicle second: with nobody asking, then after each request."""

    unasked: dict[str, float]
    """Every type a silent client received in its first ``silent_s``."""
    unasked_once: dict[str, float]
    """Types that came exactly once while silent -> when."""
    silent_s: float
    requested: dict[str, float]
    """After REQUEST_DATA_STREAM POSITION 5 Hz, EXTENDED_STATUS 2 Hz and
    SET_MESSAGE_INTERVAL ATTITUDE 100 ms (10 Hz)."""
    changed: dict[str, float]
    """Then SET_MESSAGE_INTERVAL GLOBAL_POSITION_INT 500 ms (2 Hz), EXTENDED_STATUS
    stopped (start_stop 0) and ATTITUDE interval -1 (off)."""
    interval_results: tuple[int, ...]
    """The MAV_RESULTs of the SET_MESSAGE_INTERVALs."""


WATCHED = (
    "HEARTBEAT", "TIMESYNC", "SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT",
    "ATTITUDE", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SYSTEM_TIME", "STATUSTEXT",
)  # fmt: skip
"""The message types whose rates the stream scenario compares."""


def stream_rates(gcs: Gcs, silent_s: float = 25.0, window_s: float = 10.0) -> StreamRates:
    """Listen without a word for ``silent_s``; then ask for streams and count each rate
    over ``window_s`` (after one settling second), change them and count again."""
    gcs.talking = False
    gcs.run_for(silent_s)
    unasked = {k: gcs.rate(k, 0.0, silent_s) for k in gcs.arrivals}
    once = {k: v[0] for k, v in gcs.arrivals.items() if len(v) == 1}
    gcs.talking = True
    gcs.request_streams(mav.MAV_DATA_STREAM_POSITION, 5)
    gcs.request_streams(mav.MAV_DATA_STREAM_EXTENDED_STATUS, 2)
    interval = mav.MAV_CMD_SET_MESSAGE_INTERVAL
    results = [gcs.command(interval, mav.MAVLINK_MSG_ID_ATTITUDE, 100_000)]
    start = gcs.now + 1.0
    gcs.run_for(1.0 + window_s)
    requested = {k: gcs.rate(k, start, start + window_s) for k in WATCHED}
    results.append(gcs.command(interval, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 500_000))
    results.append(gcs.command(interval, mav.MAVLINK_MSG_ID_ATTITUDE, -1))
    gcs.request_streams(mav.MAV_DATA_STREAM_EXTENDED_STATUS, 0, start=False)
    start = gcs.now + 1.0
    gcs.run_for(1.0 + window_s)
    changed = {k: gcs.rate(k, start, start + window_s) for k in WATCHED}
    return StreamRates(
        unasked=unasked,
        unasked_once=once,
        silent_s=silent_s,
        requested=requested,
        changed=changed,
        interval_results=tuple(results),
    )


# ------------------------------------------------------------------ 6. parameters


@dataclass(frozen=True)
class ParamValue:
    value: float
    type: int


@dataclass(frozen=True)
class Parameters:
    """What PARAM_REQUEST_READ and PARAM_SET answer (None: no answer)."""

    read: dict[str, ParamValue | None]
    """By name, before any change (MAV1_POSITION after the stream scenario asked 5 Hz)."""
    set_echo: ParamValue | None
    """The PARAM_VALUE that answers PARAM_SET GUID_TIMEOUT 5."""
    read_back: ParamValue | None
    unknown_set: ParamValue | None
    """The answer to a PARAM_SET of a name that does not exist."""
    unknown_read: ParamValue | None
    stream_set_rate: float
    """GLOBAL_POSITION_INT per second after PARAM_SET MAV1_POSITION 1."""


READ = (
    "MAV_SYSID", "MAV_GCS_SYSID", "GUID_TIMEOUT", "WPNAV_SPEED", "LAND_SPEED",
    "MAV1_POSITION", "FENCE_ENABLE", "SYSID_THISMAV", "SR0_POSITION",
)  # fmt: skip


def _param(gcs: Gcs, send: Callable[[], None], name: str) -> ParamValue | None:
    send()
    try:
        msg = gcs.wait("PARAM_VALUE", lambda m: m.param_id == name, 2.0)
    except NoAnswer:
        return None
    return ParamValue(float(msg.param_value), int(msg.param_type))


def parameters(gcs: Gcs) -> Parameters:
    """Read some parameters by name, set one and read it back, try names that do not
    exist, and set a stream rate by its parameter."""
    mavp = gcs.mav

    def read(name: str) -> ParamValue | None:
        return _param(
            gcs, lambda: mavp.param_request_read_send(gcs.system, 1, name.encode(), -1), name
        )

    def write(name: str, value: float, kind: int) -> ParamValue | None:
        return _param(
            gcs, lambda: mavp.param_set_send(gcs.system, 1, name.encode(), value, kind), name
        )

    values = {name: read(name) for name in READ}
    echo = write("GUID_TIMEOUT", 5.0, mav.MAV_PARAM_TYPE_REAL32)
    back = read("GUID_TIMEOUT")
    write("GUID_TIMEOUT", 3.0, mav.MAV_PARAM_TYPE_REAL32)
    unknown_set = write("NO_SUCH_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    unknown_read = read("NO_SUCH_PARAM")
    write("MAV1_POSITION", 1, mav.MAV_PARAM_TYPE_INT16)
    gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0)
    start = gcs.now + 1.0
    gcs.run_for(6.0)
    return Parameters(
        read=values,
        set_echo=echo,
        read_back=back,
        unknown_set=unknown_set,
        unknown_read=unknown_read,
        stream_set_rate=gcs.rate("GLOBAL_POSITION_INT", start, start + 5.0),
    )


# ------------------------------------------------------------------ 3. GUIDED velocity


@dataclass(frozen=True)
class Track:
    """(time, north, east, up) samples from home, from GLOBAL_POSITION_INT."""

    samples: tuple[tuple[float, float, float, float], ...] = field(default_factory=tuple)

    def at(self, t: float) -> tuple[float, float, float]:
        """Position at vehicle time ``t`` (linear between samples)."""
        s = self.samples
        for (t0, *p0), (t1, *p1) in itertools.pairwise(s):
            if t0 <= t <= t1:
                w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
                return tuple(a + w * (b - a) for a, b in zip(p0, p1, strict=True))  # type: ignore[return-value]
        raise ValueError(f"no samples around t = {t:.2f} ({s[0][0]:.2f} .. {s[-1][0]:.2f})")


def track(gcs: Gcs) -> tuple[list[tuple[float, float, float, float]], Callable[[], None]]:
    """Start recording the vehicle's track; returns the samples and a stop function."""
    samples: list[tuple[float, float, float, float]] = []

    def watch(now: float, msg: Any) -> None:
        if msg.get_type() == "GLOBAL_POSITION_INT" and "HOME_POSITION" in gcs.last:
            samples.append((msg.time_boot_ms / 1000.0, *gcs.local()))

    gcs.watchers.append(watch)
    return samples, lambda: gcs.watchers.remove(watch)


def arm_in_guided(gcs: Gcs, limit_s: float = 80.0) -> float:
    """Streams at 10 Hz (positions), GUIDED, ARM retried every second until accepted."""
    end = gcs.now + limit_s
    gcs.request_streams(mav.MAV_DATA_STREAM_ALL, 4)
    gcs.request_streams(mav.MAV_DATA_STREAM_POSITION, 10)
    gcs.run_until("a HOME_POSITION", lambda: "HOME_POSITION" in gcs.last, limit_s)
    while gcs.set_mode(GUIDED) != mav.MAV_RESULT_ACCEPTED or gcs.mode() != GUIDED:
        gcs.run_for(1.0)
    while True:
        if gcs.now > end:
            raise NoAnswer("ARM never accepted")
        if gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED:
            return gcs.now
        gcs.run_for(1.0)


@dataclass(frozen=True)
class TakeoffWithSetpoints:
    """NAV_TAKEOFF to 5 m; at 2 m, (2, 1) m/s north/east for 4 s at 5 Hz."""

    takeoff_result: int
    start: float
    """Vehicle time of the first setpoint."""
    moved_north: float
    moved_east: float
    """Metres from the first setpoint to 4 s later."""
    up_at_start: float
    up_at_end: float
    """Height at the first setpoint and 4 s later, m."""
    up_max: float
    """Highest height in the 4 s."""


def takeoff_with_setpoints(
    gcs: Gcs, target: float = 5.0, start_at: float = 2.0, vel: tuple[float, float] = (2.0, 1.0)
) -> TakeoffWithSetpoints:
    samples, stop = track(gcs)
    result = gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, target)
    gcs.run_until("2 m up", lambda: bool(samples) and samples[-1][3] >= start_at, 20.0)
    start = gcs.now
    gcs.run_for(4.0, SETPOINT_PERIOD, lambda: gcs.velocity(*vel))
    end = start + 4.0
    gcs.run_for(0.5, SETPOINT_PERIOD, lambda: gcs.velocity(*vel))
    stop()
    path = Track(tuple(samples))
    n0, e0, u0 = path.at(start)
    n1, e1, u1 = path.at(end)
    return TakeoffWithSetpoints(
        takeoff_result=result,
        start=start,
        moved_north=n1 - n0,
        moved_east=e1 - e0,
        up_at_start=u0,
        up_at_end=u1,
        up_max=max(s[3] for s in samples if start <= s[0] <= end),
    )


def hover(gcs: Gcs, seconds: float) -> None:
    """Zero-velocity setpoints for ``seconds``: stop and settle."""
    gcs.run_for(seconds, SETPOINT_PERIOD, lambda: gcs.velocity(0.0, 0.0, 0.0))


@dataclass(frozen=True)
class StepResponse:
    """2 m/s north for 10 s at 5 Hz, then nothing: GUID_TIMEOUT and the brake."""

    moved_10s: float
    """Metres north from the first setpoint to 10 s later."""
    speed_at: tuple[float, ...]
    """North m/s (GLOBAL_POSITION_INT vx) at 0.5, 1, 1.5, 2 s after the first setpoint."""
    kept_s: float
    """Vehicle seconds after the last setpoint until the speed fell under 1.5 m/s."""
    moved_after: float
    """Metres north from the last setpoint until it stood still."""
    mode_after: int | None
    armed_after: bool
    up_drift: float
    """Height change over the whole run, m."""


def step_response(gcs: Gcs, speed: float = 2.0, seconds: float = 10.0) -> StepResponse:
    samples, stop = track(gcs)
    speeds: list[tuple[float, float]] = []

    def watch(now: float, msg: Any) -> None:
        if msg.get_type() == "GLOBAL_POSITION_INT":
            speeds.append((msg.time_boot_ms / 1000.0, msg.vx / 100.0))

    gcs.watchers.append(watch)
    gcs.run_for(0.5)
    start = gcs.now
    gcs.run_for(seconds, SETPOINT_PERIOD, lambda: gcs.velocity(speed, 0.0))
    last = gcs.now
    gcs.run_until(
        "a stop", lambda: bool(speeds) and speeds[-1][0] > last + 1 and speeds[-1][1] < 0.05, 15.0
    )
    gcs.run_for(2.0)
    stop()
    gcs.watchers.remove(watch)
    path = Track(tuple(samples))

    def speed_at(t: float) -> float:
        return next(v for when, v in speeds if when >= t)

    slow = next(when for when, v in speeds if when > last and v < 1.5)
    n_start = path.at(start)[0]
    return StepResponse(
        moved_10s=path.at(start + seconds)[0] - n_start,
        speed_at=tuple(speed_at(start + dt) for dt in (0.5, 1.0, 1.5, 2.0)),
        kept_s=slow - last,
        moved_after=samples[-1][1] - path.at(last)[0],
        mode_after=gcs.mode(),
        armed_after=gcs.armed(),
        up_drift=samples[-1][3] - path.at(start)[2],
    )


# ------------------------------------------------------------------ 5. mode changes


@dataclass(frozen=True)
class ModeChanges:
    """A ground station switches modes of a vehicle hovering in GUIDED."""

    loiter_result: int
    loiter_climb: float
    """m/s up in LOITER with no RC input (mean over 3 s)."""
    loiter_rc_climb: float
    """m/s up in LOITER with RC 1-4 held at 1500 by RC_CHANNELS_OVERRIDE from 255."""
    set_mode_ack: int | None
    """The COMMAND_ACK (command 11) that answers a SET_MODE message to GUIDED, if any."""
    set_mode_mode: int | None
    brake_result: int
    brake_mode: int | None
    brake_speed_at: tuple[float, ...]
    """Ground speed 0.5, 1 and 2 s after BRAKE from 2 m/s north, m/s."""
    brake_distance: float
    """Metres flown from the BRAKE until it stood still."""
    unknown_result: int
    """DO_SET_MODE to mode 99."""
    no_custom_flag_result: int
    """DO_SET_MODE GUIDED with param 1 = 0 (no custom-mode flag)."""
    mode_after: int | None
    """Mode after the no-flag request."""


def _speeds(gcs: Gcs) -> tuple[list[tuple[float, float]], Callable[[], None]]:
    """Start recording (time, ground speed) from GLOBAL_POSITION_INT; returns a stop."""
    speeds: list[tuple[float, float]] = []

    def watch(now: float, msg: Any) -> None:
        if msg.get_type() == "GLOBAL_POSITION_INT":
            speeds.append((msg.time_boot_ms / 1000.0, math.hypot(msg.vx, msg.vy) / 100.0))

    gcs.watchers.append(watch)
    return speeds, lambda: gcs.watchers.remove(watch)


def _climb(gcs: Gcs, seconds: float, tick: Callable[[], None] | None = None) -> float:
    """Mean m/s up over ``seconds``, from the positions' own timestamps."""
    samples, stop = track(gcs)
    gcs.run_for(seconds, 0.2, tick)
    stop()
    (t0, _, _, up0), (t1, _, _, up1) = samples[0], samples[-1]
    return (up1 - up0) / (t1 - t0)


def mode_changes(gcs: Gcs) -> ModeChanges:
    """From a GUIDED hover: LOITER (no RC, then RC centred), SET_MODE GUIDED, BRAKE, an
    unknown mode, and a DO_SET_MODE without the custom-mode flag."""

    def sticks() -> None:
        gcs.mav.rc_channels_override_send(gcs.system, 1, 1500, 1500, 1500, 1500, *[0] * 4)

    loiter = gcs.set_mode(LOITER)
    gcs.run_for(0.5)
    climb = _climb(gcs, 2.0)
    gcs.run_for(1.0, 0.2, sticks)
    climb_rc = _climb(gcs, 3.0, sticks)
    acks_before = len(gcs.acks)
    gcs.mav.set_mode_send(gcs.system, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    gcs.run_for(1.0)
    set_mode_ack = next((r for _, c, r in gcs.acks[acks_before:] if c == 11), None)
    set_mode_mode = gcs.mode()
    hover(gcs, 1.0)
    gcs.run_for(3.0, SETPOINT_PERIOD, lambda: gcs.velocity(2.0, 0.0))
    speeds, stop = _speeds(gcs)
    north0 = gcs.local()[0]
    brake = gcs.set_mode(17)
    start = gcs.now
    gcs.run_for(3.0)
    stop()
    brake_mode = gcs.mode()
    brake_speed_at = tuple(next(v for t, v in speeds if t >= start + dt) for dt in (0.5, 1.0, 2.0))
    brake_distance = gcs.local()[0] - north0
    unknown = gcs.set_mode(99)
    no_flag = gcs.command(mav.MAV_CMD_DO_SET_MODE, 0, GUIDED)
    gcs.run_for(1.0)
    mode_after = gcs.mode()
    gcs.set_mode(GUIDED)
    hover(gcs, 2.0)
    return ModeChanges(
        loiter_result=loiter,
        loiter_climb=climb,
        loiter_rc_climb=climb_rc,
        set_mode_ack=set_mode_ack,
        set_mode_mode=set_mode_mode,
        brake_result=brake,
        brake_mode=brake_mode,
        brake_speed_at=brake_speed_at,
        brake_distance=brake_distance,
        unknown_result=unknown,
        no_custom_flag_result=no_flag,
        mode_after=mode_after,
    )


# ------------------------------------------------------------------ 4. takeoff, land, RTL


def _landed_state(gcs: Gcs) -> int | None:
    ess = gcs.last.get("EXTENDED_SYS_STATE")
    return None if ess is None else int(ess.landed_state)


@dataclass(frozen=True)
class Takeoff:
    """NAV_TAKEOFF to ``target`` m from the ground, armed in GUIDED."""

    result: int
    lift_off_s: float
    """Command to 0.2 m up."""
    reach_s: float
    """Command to 95 % of the target."""
    max_climb: float
    """Fastest climb, m/s."""
    up_max: float
    up_settled: float
    """Height 5 s after reaching 95 %."""


def takeoff(gcs: Gcs, target: float = 5.0) -> Takeoff:
    samples, stop = track(gcs)
    start = gcs.now
    result = gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, target)
    lift = gcs.run_until("lift-off", lambda: gcs.local()[2] >= 0.2, 20.0)
    reach = gcs.run_until("the takeoff height", lambda: gcs.local()[2] >= 0.95 * target, 30.0)
    hover(gcs, 5.0)
    stop()
    climbs = [(b[3] - a[3]) / (b[0] - a[0]) for a, b in itertools.pairwise(samples) if b[0] > a[0]]
    return Takeoff(
        result=result,
        lift_off_s=lift - start,
        reach_s=reach - start,
        max_climb=max(climbs),
        up_max=max(s[3] for s in samples),
        up_settled=gcs.local()[2],
    )


@dataclass(frozen=True)
class Landing:
    """LAND (NAV_LAND) or RTL (DO_SET_MODE) from a hover until disarmed."""

    result: int
    up_start: float
    away_start: float
    """Horizontal metres from home when it began."""
    up_max: float
    """Highest height on the way (RTL climbs to RTL_ALT first)."""
    home_s: float
    """Vehicle seconds until within 1 m of home horizontally (RTL)."""
    descent_rate: float
    """Median m/s down over the descent's last 3 m."""
    touchdown_s: float
    """Vehicle seconds until under 0.1 m up."""
    disarmed_s: float
    """Vehicle seconds until disarmed."""
    away_end: float
    mode_end: int | None


def land_or_rtl(gcs: Gcs, how: str) -> Landing:
    samples, stop = track(gcs)
    north, east, up0 = gcs.local()
    start = gcs.now
    if how == "rtl":
        result = gcs.set_mode(RTL)
    else:
        result = gcs.command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0)
    home = math.nan
    if how == "rtl":
        home = gcs.run_until("over home", lambda: math.hypot(*gcs.local()[:2]) < 1.0, 60.0)
    down = gcs.run_until("touchdown", lambda: gcs.local()[2] < 0.1, 90.0)
    disarmed = gcs.run_until("disarmed", lambda: not gcs.armed(), 30.0)
    gcs.run_for(1.0)
    stop()
    low = [s for s in samples if 0.3 < s[3] < 3.0 and s[0] > start]
    rates = sorted((a[3] - b[3]) / (b[0] - a[0]) for a, b in itertools.pairwise(low) if b[0] > a[0])
    return Landing(
        result=result,
        up_start=up0,
        away_start=math.hypot(north, east),
        up_max=max(s[3] for s in samples),
        home_s=home - start,
        descent_rate=rates[len(rates) // 2] if rates else math.nan,
        touchdown_s=down - start,
        disarmed_s=disarmed - start,
        away_end=math.hypot(*gcs.local()[:2]),
        mode_end=gcs.mode(),
    )


def climb_by(gcs: Gcs, metres: float, speed: float = 1.5) -> None:
    """Velocity setpoints up for ``metres``, then a hover."""
    gcs.run_for(metres / speed, SETPOINT_PERIOD, lambda: gcs.velocity(0.0, 0.0, -speed))
    hover(gcs, 3.0)


def fly_north(gcs: Gcs, metres: float, speed: float = 2.0) -> None:
    """Velocity setpoints north for ``metres``, then a hover."""
    gcs.run_for(metres / speed, SETPOINT_PERIOD, lambda: gcs.velocity(speed, 0.0))
    hover(gcs, 3.0)


@dataclass(frozen=True)
class Flight:
    """Everything the flight program measured, in order."""

    boot: BootTimeline
    takeoff_with_setpoints: TakeoffWithSetpoints
    step: StepResponse
    modes: ModeChanges
    rtl: Landing
    takeoff: Takeoff
    land: Landing
    vehicle_s: float
    wall_s: float


def flight(gcs: Gcs) -> Flight:
    """The whole flight program on one cold vehicle: boot, a takeoff flown with
    setpoints, a velocity step and its timeout, mode changes, RTL, takeoff and LAND."""
    wall = time.monotonic()
    boot = boot_timeline(gcs)
    arm_in_guided(gcs)
    climb = takeoff_with_setpoints(gcs)
    hover(gcs, 4.0)
    step = step_response(gcs)
    climb_by(gcs, 8.0)
    modes = mode_changes(gcs)
    rtl = land_or_rtl(gcs, "rtl")
    arm_in_guided(gcs)
    up = takeoff(gcs)
    fly_north(gcs, 4.0)
    down = land_or_rtl(gcs, "land")
    return Flight(
        boot=boot,
        takeoff_with_setpoints=climb,
        step=step,
        modes=modes,
        rtl=rtl,
        takeoff=up,
        land=down,
        vehicle_s=gcs.now,
        wall_s=time.monotonic() - wall,
    )
