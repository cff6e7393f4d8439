"""The live on-board agent: fly a real or simulated autopilot to the gas source over MAVLink.

One decision per ``decision_period`` of vehicle time: telemetry, gas and ranging in,
Algorithm 1 state, the policy (the same perception, policy and safety code as offline
training, with a batch of one), the action-level safety rules, then a velocity. A separate
setpoint thread re-sends the current velocity at ``setpoint_rate_hz`` (vehicle time), so
neither PX4's offboard loss nor ArduPilot's GUID_TIMEOUT triggers while the companion is
healthy, and clips every setpoint it sends against the geofence with the newest position.

Safety between the policy and the autopilot (every intervention logged with its reason):

- geofence: the mission's area (less ``safety.geofence_margin``) and altitude band; a
  velocity that could not stop before the fence is cut to one that can, and a vehicle found
  outside is flown back in;
- speed limit ``safety.max_speed``; the separation and obstacle rules of ``safety``;
- operator override: a mode change away from GUIDED/OFFBOARD by anyone else stops the
  commanding at once, for good;
- link loss: no autopilot HEARTBEAT for ``safety.link_timeout_s`` vehicle seconds (and at
  least ``safety.link_timeout_wall_s`` of wall time) stops commanding; the autopilot's own
  failsafes stay in charge;
- position or gas older than ``safety.stale_s``, or a policy that raises or gives NaN: the
  vehicle holds;
- battery at or below ``safety.battery_rtl_percent``: return to launch.

Every one of these settings is the mission's (``safety.*``), as in training.

Timeouts and pacing are judged on the vehicle's clock (``MavlinkLink.speedup``), so the
companion behaves the same against a SITL at ``--speedup 10`` as at 1.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Literal, Protocol

import numpy as np
import torch

from companion.core.actions import N_ACTIONS, velocity_setpoints
from companion.core.belief import tracked_belief
from companion.core.geofence import Geofence
from companion.core.likelihood_arrival import likelihood_arrival
from companion.core.perception import build_state, onboard_arrived, peer_arrived, reward
from companion.core.safety import clear_column
from companion.core.step import gradient_actions, intended_actions, perception_config, safe_actions
from companion.onboard.autopilot_fence import install_autopilot_fence
from companion.onboard.learner import OnboardLearner
from companion.onboard.link import MAV, CommandRefused, LinkError, Telemetry, VehicleLink
from companion.onboard.search import LiveBaseline, LiveSearch, arrival_level, live_detection_level
from companion.onboard.swarm_link import SwarmLink
from companion.onboard.tally import (
    EpisodeTally,
    jsonable,
    percentile,
    setpoint_jitter_ms,
    setpoint_rate,
)
from companion.onboard.vehicle_state import latest_reason
from companion.onboard.virtual_gas import VirtualGas
from missions import Mission

__all__ = ["Agent", "FlyOptions", "LiveReadings"]

log = logging.getLogger("companion.onboard.agent")

EndAction = Literal["land", "rtl", "hold"]

CONTROL_MODE_RETRY_S = 5.0
"""Vehicle seconds a "not now" refusal of GUIDED / OFFBOARD after takeoff is retried."""


@dataclass(frozen=True)
class FlyOptions:
    """How the live agent flies; times are vehicle seconds."""

    decision_period_s: float
    setpoint_rate_hz: float = 10.0
    """Setpoints per vehicle second (>= 5 keeps PX4's and ArduPilot's timeouts away)."""
    takeoff_altitude: float = 10.0
    time_limit_s: float = 300.0
    """Search time after takeoff; then the end action."""
    hold_s: float = 3.0
    """How long to hold at the source before the end action."""
    clear_column_s: float = 10.0
    """After the hold, at most this long to move aside from a neighbour below or above
    (within ``safety.min_separation`` horizontally) before the end action anyway."""
    end: EndAction = "land"
    arm: bool = True
    """The companion may arm the vehicle (else it waits for the pilot to)."""
    ready_timeout_s: float = 120.0
    """Wall seconds to wait for the autopilot to be ready: its HEARTBEAT, a position, home,
    the pre-arm checks, and an accepted GUIDED and ARM (refusals are retried until then).
    A cold ArduCopter takes ~42 vehicle seconds (MAVLINK_NOTES)."""
    home_request_period_s: float = 2.0
    """Vehicle seconds between GET_HOME_POSITION requests while home is missing (as MAVSDK
    and MAVProxy pace theirs); a telemetry radio has no room for a flood."""
    arm_retry_period_s: float = 1.0
    """Vehicle seconds between retries of a command refused as "not now"."""
    autopilot_fence: bool = True
    """Before arming, write the area and altitude band into the autopilot's own geofence
    with a breach action, and read it back (companion.onboard.autopilot_fence): it holds even if
    the companion dies."""


@dataclass(frozen=True)
class LiveReadings:
    """One UAV's sensor values as perception's ``RawReadings`` (batch of one)."""

    gas: np.ndarray
    nearest_offset: np.ndarray
    nearest_clearance: np.ndarray


@dataclass
class _Shared:
    """State the decision loop and the setpoint thread share (under ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    commanding: bool = False
    in_control: bool = False
    """The autopilot has been seen in the control mode since the companion took it."""
    stop_reason: str | None = None
    sent_wall: list[float] = field(default_factory=list)
    clipped: bool = False


class PolicyLike(Protocol):
    """What the agent flies: ``ActorCritic`` (or any object with its ``act``)."""

    def act(
        self, obs: np.ndarray, generator: torch.Generator, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class Agent:
    """Flies one vehicle through one search; ``run`` returns the summary."""

    def __init__(
        self,
        link: VehicleLink,
        mission: Mission,
        options: FlyOptions,
        *,
        policy: PolicyLike | None = None,
        baseline: str | None = None,
        learner: OnboardLearner | None = None,
        virtual_gas: VirtualGas | None = None,
        log_file: Path | IO[str] | None = None,
        seed: int = 0,
        progress: Callable[[str], None] | None = None,
        swarm: SwarmLink | None = None,
    ) -> None:
        """``progress``: called with a one-line status while the agent waits for the
        autopilot ("waiting for the autopilot: Arm: Need Position Estimate (31 s)").
        ``swarm``: the other companions' positions, for the separation rule, beside the
        neighbours the vehicle's own payload reports. ``baseline``: fly a search baseline
        (``cast-surge``, ``infotaxis``; companion.core.search_policies) instead of a policy."""
        self.link = link
        self.swarm = swarm
        if swarm is not None:
            swarm.attach(self.swarm_state)
        self._progress = progress
        self._ready_deadline = math.inf
        self._waiting_since = time.monotonic()
        self._last_wait: str | None = None
        self.mission = mission
        self.opt = options
        self.policy = policy
        self.learner = learner
        self._move: tuple[int, np.ndarray] | None = None
        """The last recorded move and the readings it was decided on (its reward waits for
        the next ranging)."""
        self.virtual_gas = virtual_gas
        arrival = arrival_level(mission)
        self.cfg = perception_config(mission, arrival, live_detection_level(mission, arrival))
        self.search: LiveSearch | None = None
        likely = likelihood_arrival(mission, arrival)
        if self.cfg.n_memory or (swarm and self.cfg.peer_arrival_fraction) or likely:
            # Also without a memory state: the shared detections feed the swarm's arrival.
            belief = (
                tracked_belief(mission, self.cfg)
                if self.cfg.state in ("belief", "guided")
                else None
            )
            self.search = LiveSearch(
                self.cfg, swarm, link.vehicle_seconds_since, mission.safety.stale_s, belief, likely
            )
        self.baseline = None if baseline is None else LiveBaseline(baseline, mission, self.cfg)
        self.fence = Geofence.from_mission(mission, options.setpoint_rate_hz)
        self._gen = torch.Generator().manual_seed(seed)
        self._shared = _Shared()
        self.interventions: Counter[str] = Counter()
        self.events: list[dict[str, Any]] = []
        self._owns_log = isinstance(log_file, Path)
        self._log: IO[str] | None = log_file.open("w") if isinstance(log_file, Path) else log_file
        self.tally = EpisodeTally(mission.episode.max_steps, self.cfg.arrival_reward)
        self.max_excursion = 0.0
        self._t0_wall = time.monotonic()
        self._streamer: threading.Thread | None = None
        self._resume = threading.Event()
        self._decision_lag_ms: list[float] = []
        self.landed = False
        self.arrived_position: list[float] | None = None
        self.arrived_by: str | None = None
        """How arrival was declared: "reading" (the concentration test) or "peer" (the
        swarm's test, near a peer's arrival)."""

    # -- the public run ---------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Connect, take control, search, end; the summary (also on a refusal or loss)."""
        reached_at: float | None = None
        end_reason = "unknown"
        try:
            self._ready()
            # Everything allocated so far (torch, pymavlink, the mission) moves out of the
            # collector's sight before any setpoint streams: a full collection of it took
            # ~100 ms here, a stalled stream (measured in bench/companion_loop.py).
            gc.collect()
            gc.freeze()
            self._take_control()
            for part in (self.search, self.baseline):
                if part is not None:
                    part.reset()
            reached_at, end_reason = self._search()
        except LinkError as err:
            end_reason = f"link_error: {err}"
            self._intervene("link_error", str(err))
        finally:
            self._release()
        if end_reason in ("arrived", "time_limit", "stopped"):
            self._finish()
        if self.learner is not None:
            # An update still out is counted in this flight's summary and log.
            self.learner.settle()
            for diagnostics in self.learner.take_diagnostics():
                self._event("ppo_update", **diagnostics)
        with self._shared.lock:
            sent = list(self._shared.sent_wall)
        summary = {
            "reached_source": reached_at is not None,
            "seconds_to_source": reached_at,
            "arrived_position_enu": self.arrived_position,
            "arrived_by": self.arrived_by,
            "end_reason": end_reason,
            "landed": self.landed,
            "max_fence_excursion_m": round(self.max_excursion, 3),
            "interventions": dict(self.interventions),
            "setpoint_rate_hz": round(setpoint_rate(sent, self.link.speedup), 2),
            "decision_latency_ms_p50": percentile(self._decision_lag_ms, 50),
            "decision_latency_ms_p99": percentile(self._decision_lag_ms, 99),
            "setpoint_jitter_ms_p99": setpoint_jitter_ms(
                sent, self.opt.setpoint_rate_hz * self.link.speedup
            ),
            "flavour": self.link.flavour,
            "episode": self.tally.row(),
            "learning": None if self.learner is None else self.learner.summary(),
            "swarm": None if self.swarm is None else self.swarm.summary(),
            "search": None if self.search is None else self.search.summary(),
            "final_position_enu": None
            if self.link.telemetry().pos_enu is None
            else [round(float(v), 3) for v in self.link.telemetry().pos_enu],  # type: ignore[union-attr]
        }
        self._event("summary", **summary)
        if self._log is not None and self._owns_log:
            self._log.close()
        return summary

    # -- phases -----------------------------------------------------------------------

    def _ready(self) -> None:
        """Wait until the autopilot says it can fly: a valid position (not 0, 0), home, gas
        readings, and its pre-arm checks where it reports them (SYS_STATUS). Home is asked
        for every ``home_request_period_s``; the wait is shown through ``progress``."""
        self._waiting_since = time.monotonic()
        self._ready_deadline = self._waiting_since + self.opt.ready_timeout_s
        flavour = self.link.wait_autopilot(self.opt.ready_timeout_s)
        self._event("autopilot", flavour=flavour, mav_type=self.link.mav_type)
        self.link.request_streams()
        next_home = 0.0
        while True:
            tel = self.link.telemetry()
            missing = self._not_ready(tel)
            if not missing:
                break
            if time.monotonic() > self._ready_deadline:
                raise LinkError(
                    f"not ready after {self.opt.ready_timeout_s:g} s: {self._why(tel, missing)}"
                )
            if not tel.home_set and time.monotonic() >= next_home:
                self.link.request_home()
                next_home = time.monotonic() + self.opt.home_request_period_s / self.link.speedup
            self._show_wait(self._why(tel, missing))
            time.sleep(0.05)
        self._event("ready", position=_r(tel.pos_enu), prearm_ok=tel.prearm_ok)

    def _not_ready(self, tel: Telemetry) -> list[str]:
        """What the autopilot still lacks before the companion may take control."""
        checks = (
            ("no position", tel.pos_enu is not None),
            ("no home", tel.home_set),
            ("no gas readings", tel.gas is not None or self.virtual_gas is not None),
            # The pilot arms with --no-arm: his checks, not ours.
            ("pre-arm checks failing", tel.prearm_ok is not False or not self.opt.arm),
        )
        return [name for name, ok in checks if not ok]

    def _why(self, tel: Telemetry, missing: list[str]) -> str:
        """ "no home, pre-arm checks failing; PreArm: ..." with the autopilot's latest word."""
        why = ", ".join(missing)
        reason = latest_reason(tel.statustext)
        return "; ".join(part for part in (why, reason) if part)

    def _show_wait(self, line: str) -> None:
        text = f"waiting for the autopilot: {line} ({time.monotonic() - self._waiting_since:.0f} s)"
        if line != self._last_wait:
            self._last_wait = line
            self._event("waiting", reason=line)
        if self._progress is not None:
            self._progress(text)

    def _until_accepted(
        self, what: str, send: Callable[[], None], deadline: float | None = None
    ) -> None:
        """``send`` a command until the autopilot accepts it: a "not now" refusal (FAILED,
        TEMPORARILY_REJECTED) is retried every ``arm_retry_period_s`` with the autopilot's
        reason shown, until ``deadline`` (monotonic; the ready deadline by default); any
        other refusal raises at once."""
        deadline = self._ready_deadline if deadline is None else deadline
        while True:
            try:
                send()
                return
            except CommandRefused as err:
                if not err.retryable or time.monotonic() > deadline:
                    reason = latest_reason(self.link.telemetry().statustext)
                    raise LinkError(f"{what}: {err}" + (f" ({reason})" if reason else "")) from err
                reason = latest_reason(self.link.telemetry().statustext)
                self._show_wait(reason or f"{what} refused (MAV_RESULT {err.result})")
            pause_end = time.monotonic() + self.opt.arm_retry_period_s / self.link.speedup
            while time.monotonic() < pause_end:
                self._show_wait(self._last_wait or what)
                time.sleep(0.05)

    def _take_control(self) -> None:
        link, opt = self.link, self.opt
        tel = link.telemetry()
        if opt.autopilot_fence:  # before arming; a fence that differs raises LinkError
            self._event("autopilot_fence", **install_autopilot_fence(link, self.mission).summary())
        if link.flavour == "ardupilot":
            # GUIDED needs a position estimate too: refused as FAILED until the EKF has one.
            self._until_accepted("GUIDED", lambda: link.set_mode("GUIDED"))
            self._arm()
            link.takeoff(opt.takeoff_altitude, tel.home_amsl)
        else:
            self._arm()
            link.takeoff(opt.takeoff_altitude, tel.home_amsl)
        waited = round(time.monotonic() - self._waiting_since, 2)
        self._event("armed_and_taking_off", waited_s=waited)
        link.wait_until(
            "takeoff",
            lambda t: t.relative_alt is not None and t.relative_alt >= 0.9 * opt.takeoff_altitude,
            vehicle_s=60.0,
        )
        self._enter_control_mode(switch=link.flavour == "px4")

    def _enter_control_mode(self, switch: bool = True) -> None:
        """Start the setpoint stream and switch to GUIDED / OFFBOARD (in that order: PX4
        admits OFFBOARD only once setpoints stream)."""
        link = self.link
        if self._streamer is not None:
            self._streamer.join(2.0)
        with self._shared.lock:
            self._shared.velocity = np.zeros(3)
            self._shared.commanding = True
            self._shared.in_control = False
            self._shared.stop_reason = None
        self._streamer = threading.Thread(target=self._stream, name="setpoints", daemon=True)
        self._streamer.start()
        if switch:
            if link.flavour == "px4":
                self._wait_for_stream()
            # PX4 answers TEMPORARILY_REJECTED while it has not yet seen the stream (a busy
            # companion or vehicle): retried for a few vehicle seconds, as MAVSDK does.
            deadline = time.monotonic() + max(2.0, CONTROL_MODE_RETRY_S / link.speedup)
            self._until_accepted("control mode", lambda: link.set_mode(link.control_mode), deadline)
        link.wait_until("control mode", link.in_control_mode, vehicle_s=5.0)
        with self._shared.lock:
            self._shared.in_control = True
        self._event("in_control", mode=link.telemetry().mode)

    def _wait_for_stream(self) -> None:
        """Until the setpoint stream has flowed for half a vehicle second (0.3 s wall at
        least) and sent a few setpoints: PX4 admits OFFBOARD only once it sees them."""
        link = self.link
        with self._shared.lock:
            before = len(self._shared.sent_wall)
        start = time.monotonic()
        least, most = max(0.3, 0.5 / link.speedup), 5.0
        while time.monotonic() - start < most:
            with self._shared.lock:
                sent = len(self._shared.sent_wall) - before
            if time.monotonic() - start >= least and sent >= 3:
                return
            time.sleep(0.02)

    def request_stop(self) -> None:
        """End the search now and land (from any thread; ``companion swarm``'s Ctrl-C)."""
        self.opt = replace(self.opt, end="land")
        self._stop_commanding("stopped")

    def request_resume(self) -> None:
        """Ask the companion to take control back after an operator override (from any
        thread; ``companion fly`` maps SIGUSR1 to it). Without a request it never does."""
        self._resume.set()

    def _arm(self) -> None:
        if self.opt.arm:
            self._until_accepted("ARM", self.link.arm)
        else:
            self._event("waiting_for_pilot_to_arm")
        self.link.wait_until("armed", lambda t: t.armed, vehicle_s=120.0)

    def _search(self) -> tuple[float | None, str]:
        """The decision loop; returns (vehicle seconds to the source or None, end reason)."""
        link, opt, safety = self.link, self.opt, self.mission.safety
        start_ms = link.telemetry().time_boot_ms
        next_ms = start_ms
        arrived_ms: int | None = None
        while True:
            # Wait for the vehicle clock to reach the next decision time.
            while True:
                stop = self._stop_reason()
                if stop == "operator_override" and self._await_resume(start_ms):
                    next_ms = link.telemetry().time_boot_ms
                    continue
                if stop is not None:
                    return self._seconds(arrived_ms, start_ms), stop
                if link.wait_position(next_ms, timeout=0.05):
                    tel = link.telemetry()
                    break
            next_ms += int(opt.decision_period_s * 1000)
            elapsed_s = (tel.time_boot_ms - start_ms) / 1000.0
            battery = tel.battery_remaining
            if battery is not None and battery <= safety.battery_rtl_percent:
                self._intervene("low_battery", f"{battery}%")
                self._stop_commanding("low_battery")
                link.return_to_launch()
                return self._seconds(arrived_ms, start_ms), "low_battery"
            if arrived_ms is not None:
                # Hold at the source, but never over or under another UAV: the end action
                # (LAND) comes straight down, and ArduCopter descends faster above
                # LAND_ALT_LOW, so two UAVs holding in one column met on the SITL swarm.
                aside = self._clear_column(tel)
                self._command(aside)
                held_s = (tel.time_boot_ms - arrived_ms) / 1000.0
                clear = not aside.any()
                if held_s >= opt.hold_s and (clear or held_s >= opt.hold_s + opt.clear_column_s):
                    if not clear:
                        self._intervene("column_not_clear", "a neighbour is still below or above")
                    return self._seconds(arrived_ms, start_ms), "arrived"
                continue
            if elapsed_s >= opt.time_limit_s:
                self._last_outcome(tel, elapsed_s)
                return None, "time_limit"
            gas_age = self._gas_age_s(tel)
            if self._tel_age_s(tel) > safety.stale_s or gas_age > safety.stale_s:
                self._intervene("stale_telemetry", f"gas {gas_age:.1f} s old")
                self._command(np.zeros(3))
                continue
            readings = self._readings(tel)
            state, arrived = self.observe(readings, tel, elapsed_s)
            self._learn(state, readings, arrived)
            if arrived:
                arrived_ms = tel.time_boot_ms
                self.tally.arrived()
                self.arrived_position = _r(tel.pos_enu)
                self._event("arrived", position=self.arrived_position)
                self._command(np.zeros(3))
                continue
            decided = self._decide(state, readings, tel)
            if decided is None:
                self._command(np.zeros(3))
                continue
            wanted, logp, value = decided
            steered = self._steer(wanted)
            action = self.safe_action(steered, readings, tel)
            velocity = velocity_setpoints(np.array([action]), self.mission.episode.speed)[0]
            self._command(velocity, send_now=True, tel=tel)
            # Telemetry in (the position this decision used arrived) -> setpoint out.
            self._decision_lag_ms.append(1e3 * (time.monotonic() - tel.received_wall))
            if self.learner is not None:
                self.learner.record(state, action, logp, value, action == wanted)
            self._move = (action, readings.gas)
            self.tally.decided()
            self._event(
                "decision",
                t=elapsed_s,
                pos=_r(tel.pos_enu),
                action=int(action),
                gas=round(float(np.mean(readings.gas)), 5),
                score=round(self.tally.score, 4),
                mode=tel.mode,
                **({"approach": True} if steered != wanted else {}),
            )

    def _last_outcome(self, tel: Telemetry, elapsed_s: float) -> None:
        """At the time limit: the last move's reward from the readings it led to (offline
        pays every move flown), and the learner's trajectory cut off there."""
        stale = self.mission.safety.stale_s
        if self._move is None or max(self._gas_age_s(tel), self._tel_age_s(tel)) > stale:
            return
        by, readings = self.arrived_by, self._readings(tel)
        state, arrived = self.observe(readings, tel, elapsed_s)
        self._learn(state, readings, arrived, cut=True)
        self.arrived_by = by  # the search is over: its last readings declare nothing

    def _learn(
        self, state: np.ndarray, readings: LiveReadings, arrived: bool, cut: bool = False
    ) -> None:
        """On-board learning: the last move's reward and ``state``, then updates taken in."""
        if self._move is not None:
            r, collided = self.move_reward(self._move, readings)
            self.tally.move(r, collided)
            if collided:
                self._intervene("collision", "ranging clearance within the UAV's radius")
            if self.learner is not None and self.learner.pending:
                self.learner.next_state(
                    state, reward=r, collided=collided, arrived=arrived, cut=cut
                )
        self._move = None
        if self.learner is None:
            return
        self.learner.poll()
        for diagnostics in self.learner.take_diagnostics():
            self._event("ppo_update", **diagnostics)

    def _await_resume(self, start_ms: int) -> bool:
        """After an override: wait (hands off) for ``request_resume`` until the time limit;
        True once control is taken back."""
        end_ms = start_ms + int(self.opt.time_limit_s * 1000)
        while self.link.telemetry().time_boot_ms < end_ms:
            if self._resume.wait(0.05):
                self._resume.clear()
                self._event("resume_requested")
                try:
                    self._enter_control_mode()
                except LinkError as err:
                    self._intervene("resume_failed", str(err))
                    return False
                return True
        return False

    def _finish(self) -> None:
        """The end action: land (and wait for touchdown), return to launch, or hold."""
        try:
            if self.opt.end == "land":
                self.link.land()
                self._event("end_action", action="land")
                self.link.wait_until(
                    "landing", lambda t: t.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND, 120.0
                )
                self.landed = True
                self._event("landed", position=_r(self.link.telemetry().pos_enu))
            elif self.opt.end == "rtl":
                self.link.return_to_launch()
                self._event("end_action", action="rtl")
        except LinkError as err:
            self._intervene("end_action_failed", str(err))

    def _release(self) -> None:
        with self._shared.lock:
            self._shared.commanding = False
        if self._streamer is not None:
            self._streamer.join(2.0)

    # -- decisions --------------------------------------------------------------------

    def _decide(
        self, state: np.ndarray, readings: LiveReadings, tel: Telemetry
    ) -> tuple[int, float, float] | None:
        """(action, log-prob, value), or None (hold) when the policy fails or gives nonsense."""
        logp = value = 0.0
        try:
            if not np.isfinite(state).all():
                raise ValueError("non-finite state")
            if self.learner is not None:
                action, logp, value = self.learner.act(state)
            elif self.baseline is not None:
                action = self.baseline.act(readings.gas, tel)
            elif self.policy is None:
                action = int(gradient_actions(readings.gas, self.cfg)[0])
            else:
                actions, logps, values = self.policy.act(state, self._gen, greedy=True)
                action, logp, value = int(actions[0]), float(logps[0]), float(values[0])
            if not (np.isfinite(logp) and np.isfinite(value)):
                raise ValueError("non-finite log-probability or value")
        except Exception as err:  # any policy failure must end in a hold
            self._intervene("policy_error", f"{type(err).__name__}: {err}")
            return None
        if not 0 <= action < N_ACTIONS:
            self._intervene("policy_error", f"action {action} out of range")
            return None
        return action, logp, value

    def observe(
        self, readings: LiveReadings, tel: Telemetry | None = None, t_s: float = 0.0
    ) -> tuple[np.ndarray, bool]:
        """The state (1, d) of the readings (the search state's memory takes them in, at
        ``tel``'s position and wind, ``t_s`` into the search), and the arrival test."""
        extra = None
        arrived = bool(onboard_arrived(readings.gas, self.cfg)[0])
        if self.search is not None and tel is not None:
            if self.cfg.n_memory:
                extra = self.search.features(readings.gas, tel, t_s)
            else:
                self.search.take_in(readings.gas, tel, t_s)
            if not arrived and self.search.likely_arrived:
                arrived, self.arrived_by = True, "likelihood"
            if not arrived and tel.pos_enu is not None:
                points = self.search.peer_arrivals()
                if peer_arrived(readings.gas, tel.pos_enu[None, :], points, self.cfg)[0]:
                    arrived, self.arrived_by = True, "peer"
                    self._event("peer_arrival", peers=len(points))
        if arrived and self.arrived_by is None:
            self.arrived_by = "reading"
        state = build_state(readings, self.cfg, extra)
        return state, arrived

    def _steer(self, action: int) -> int:
        """The last metres by the likelihood test's posterior (``episode.likelihood_approach``,
        as offline): its move where the posterior is sure, else ``action``."""
        likely = None if self.search is None else self.search.likelihood
        if likely is None or not likely.approach:
            return action
        return int(likely.steer(np.array([action]))[0])

    def safe_action(self, action: int, readings: LiveReadings, tel: Telemetry) -> int:
        """The offline episode's safety rules (``companion.core.step.safe_actions``) for this UAV,
        with the neighbours its payload and the swarm link report, each on its move."""
        neighbours, moving = tel.neighbours, tel.neighbour_velocities
        if self.swarm is not None:
            shared, shared_vel = self.swarm.neighbours()
            neighbours, moving = np.vstack([neighbours, shared]), np.vstack([moving, shared_vel])
        position = tel.pos_enu if tel.pos_enu is not None else np.full(3, np.nan)
        chosen = safe_actions(
            self.mission,
            np.array([action]),
            velocities=(tel.vel_enu if tel.vel_enu is not None else np.zeros(3))[None, :],
            nearest_offset=readings.nearest_offset,
            nearest_clearance=readings.nearest_clearance,
            positions=position[None, :],
            active=np.ones(1, dtype=bool),
            other_positions=neighbours if tel.pos_enu is not None else None,
            other_actions=intended_actions(moving, self.mission.episode.speed),
        )
        if int(chosen[0]) != action:
            self._intervene("safety_rule", f"action {action} -> {int(chosen[0])}")
        return int(chosen[0])

    def move_reward(
        self, move: tuple[int, np.ndarray], readings: LiveReadings
    ) -> tuple[float, bool]:
        """A move's reward once the next ``readings`` are in, and whether it collided:
        Algorithm 2 with the collision in place of the move's reward, exactly as the
        offline episode pays it. ``move``: (action flown, the (1, k) gas it was decided on)."""
        collided = readings.nearest_clearance <= self.mission.swarm.uav_radius
        action, gas_before = move
        r = reward(np.array([action]), gas_before, collided, np.zeros(1, bool), self.cfg)
        return float(r[0]), bool(collided[0])

    def _clear_column(self, tel: Telemetry) -> np.ndarray:
        """(3,) a horizontal velocity away from every neighbour closer than
        ``safety.min_separation`` horizontally (above or below: the landing column), at
        half the mission's speed; zeros when the column is clear."""
        neighbours = tel.neighbours
        if self.swarm is not None:
            neighbours = np.vstack([neighbours, self.swarm.neighbours()[0]])
        if tel.pos_enu is None:
            return np.zeros(3)
        speed = 0.5 * self.mission.episode.speed
        return clear_column(tel.pos_enu, neighbours, self.mission.safety.min_separation, speed)

    def swarm_state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """This vehicle's position and its intended velocity, for the other companions:
        the velocity it commands while it does, else the one it flies (a landing)."""
        tel = self.link.telemetry()
        if tel.pos_enu is None:
            return None
        with self._shared.lock:
            commanding = self._shared.commanding
            velocity = self._shared.velocity.copy()
        if not commanding:
            velocity = tel.vel_enu if tel.vel_enu is not None else np.zeros(3)
        return tel.pos_enu, velocity

    def _readings(self, tel: Telemetry) -> LiveReadings:
        if self.virtual_gas is not None and tel.pos_enu is not None:
            gas = self.virtual_gas.read(tel.pos_enu)
        else:
            assert tel.gas is not None
            gas = tel.gas
        offset = tel.nearest_offset if tel.nearest_offset is not None else np.zeros(3)
        clearance = tel.nearest_clearance if tel.nearest_clearance is not None else math.inf
        return LiveReadings(
            gas=gas[None, :],
            nearest_offset=offset[None, :],
            nearest_clearance=np.array([clearance]),
        )

    def _tel_age_s(self, tel: Telemetry) -> float:
        return self.link.vehicle_seconds_since(tel.received_wall)

    def _gas_age_s(self, tel: Telemetry) -> float:
        if self.virtual_gas is not None:
            return 0.0  # sampled at the reported position, which has its own staleness check
        if tel.gas_time_usec is None:
            return math.inf
        return max(0.0, tel.time_boot_ms / 1000.0 - tel.gas_time_usec / 1e6)

    # -- the setpoint thread ----------------------------------------------------------

    def _command(
        self, velocity: np.ndarray, send_now: bool = False, tel: Telemetry | None = None
    ) -> None:
        """The velocity the setpoint thread streams; ``send_now`` also sends it at once
        (clipped like every setpoint), so a decision does not wait for the next tick."""
        with self._shared.lock:
            self._shared.velocity = np.asarray(velocity, dtype=np.float64)
            commanding = self._shared.commanding
        if send_now and commanding:
            tel = tel if tel is not None else self.link.telemetry()
            if tel.pos_enu is not None:
                self.link.send_velocity_enu(self._limit(np.asarray(velocity, float), tel))

    def _stop_reason(self) -> str | None:
        with self._shared.lock:
            return self._shared.stop_reason

    def _stop_commanding(self, reason: str) -> None:
        with self._shared.lock:
            self._shared.commanding = False
            if self._shared.stop_reason is None:
                self._shared.stop_reason = reason

    def _stream(self) -> None:
        link, opt, safety = self.link, self.opt, self.mission.safety
        clipped_before = False
        next_wall = time.monotonic()
        while True:
            with self._shared.lock:
                if not self._shared.commanding:
                    return
                velocity = self._shared.velocity.copy()
            tel = link.telemetry()
            self._track_fence(tel)
            silent_wall = time.monotonic() - tel.heartbeat_wall
            if (
                link.vehicle_seconds_since(tel.heartbeat_wall) > safety.link_timeout_s
                and silent_wall > safety.link_timeout_wall_s
            ):
                self._intervene("link_lost", "no autopilot HEARTBEAT")
                self._stop_commanding("link_lost")
                return
            with self._shared.lock:
                watching = self._shared.in_control
            if watching and not link.in_control_mode(tel):
                # Same response either way: stop, never take control back. The label tells
                # a pilot's switch from the autopilot's own failsafe (e.g. PX4's offboard
                # loss after a setpoint gap), as its STATUSTEXT says.
                texts = " ".join(tel.statustext[-5:]).lower()
                failsafe = "failsafe" in texts or ("offboard" in texts and "lost" in texts)
                failsafe = failsafe or "fence breached" in texts  # the autopilot's fence
                reason = "autopilot_failsafe" if failsafe else "operator_override"
                self._intervene(reason, f"mode changed to {tel.mode}")
                self._stop_commanding(reason)
                return
            if (
                tel.pos_enu is None
                or link.vehicle_seconds_since(tel.received_wall) > safety.stale_s
            ):
                velocity = np.zeros(3)
            else:
                limited = self._limit(velocity, tel)
                clipped = not np.allclose(limited, velocity)
                if clipped and not clipped_before:
                    self._intervene("geofence", f"{_r(velocity)} -> {_r(limited)}")
                clipped_before = clipped
                velocity = limited
            if not np.isfinite(velocity).all():
                velocity = np.zeros(3)
            link.send_velocity_enu(velocity)
            with self._shared.lock:
                self._shared.sent_wall.append(time.monotonic())
            # A fixed schedule (not sleep-after-work), re-based if it fell behind.
            next_wall += 1.0 / (opt.setpoint_rate_hz * link.speedup)
            pause = next_wall - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            else:
                next_wall = time.monotonic()

    def _limit(self, velocity: np.ndarray, tel: Telemetry) -> np.ndarray:
        """Speed limit, then the geofence (``companion.core.geofence``) at the newest position."""
        assert tel.pos_enu is not None
        position = np.array([tel.pos_enu[0], tel.pos_enu[1], tel.relative_alt or 0.0])
        return self.fence.limit(velocity, position)

    def _track_fence(self, tel: Telemetry) -> None:
        if tel.pos_enu is None:
            return
        up = tel.relative_alt if tel.landed_state == MAV.MAV_LANDED_STATE_IN_AIR else None
        self.max_excursion = max(self.max_excursion, self.fence.excursion(tel.pos_enu[:2], up))

    # -- records ----------------------------------------------------------------------

    def _seconds(self, arrived_ms: int | None, start_ms: int) -> float | None:
        return None if arrived_ms is None else (arrived_ms - start_ms) / 1000.0

    def _intervene(self, reason: str, detail: str) -> None:
        self.interventions[reason] += 1
        log.warning("intervention %s: %s", reason, detail)
        self._event("intervention", reason=reason, detail=detail)

    def _event(self, kind: str, **data: Any) -> None:
        record = {"wall_s": round(time.monotonic() - self._t0_wall, 4), "event": kind, **data}
        self.events.append(record)
        if self._log is not None:
            self._log.write(json.dumps(record, default=jsonable) + "\n")
            self._log.flush()


def _r(v: np.ndarray | None) -> list[float] | None:
    return None if v is None else [round(float(x), 3) for x in v]
