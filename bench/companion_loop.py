"""The live companion's control loop: decision latency and setpoint jitter, with and without
PPO running beside it.

Each configuration flies the same vehicle (sim_vehicle, PX4 flavour, PX4-style UDP link on
loopback, in this process) with the same trained checkpoint for the same vehicle time,
side by side in one run:

- ``fly``: the checkpoint, greedy, no learning;
- ``learn``: the same, learning on board with the real ``OnboardLearner`` (a subclass that
  only notes when each update goes out and comes back): a PPO update every
  ``learning.horizon`` decisions (20: one every 4 wall seconds at speedup 5) in its learner
  process, which also writes a checkpoint after each (issue 11 item 6; the update ran on a
  thread of this interpreter before);
- ``ppo-busy``: no learning, but a thread of this interpreter runs PPO updates back to back
  on a synthetic batch for the whole flight (the worst case the GIL can make).

Last, ``host``: how late a bare ``time.sleep(0.01)`` loop wakes with nothing else running,
the floor the host puts under every jitter figure above.

Decision latency: from the arrival of the position a decision used to its setpoint leaving
(wall ms). Jitter: |interval - target| between streamed setpoints (wall ms: p99, the
largest, and how many intervals were over 10 ms off). A flight of 40 vehicle seconds
streams 400 setpoints, so its p99 is the 4th-worst interval and one stall after an update
may not show in it: the largest does. For ``learn``, the intervals that end while an update
is out (from the batch leaving to the control loop taking the result in, plus two setpoint
periods) are also counted apart: "during updates" (for ``ppo-busy``, every interval), and
the rest of the same flight ("outside updates") is the baseline under the same host noise.
The arrival test is switched off (arrival_concentration huge) so that every flight lasts
the whole time.

``--sim thread`` (the default) runs the simulator on a thread of this process, sharing the
GIL with the companion's threads: an upper bound for a companion whose autopilot is another
machine. ``--sim process`` runs it as its own ``sim-vehicle`` process, as a SITL or a real
flight controller would be; ``--sim thread,process`` flies both, side by side.

``--load N`` keeps N busy-looping processes running beside every flight and the host loop:
the other work a companion computer does (and a host shared with other jobs), under which a
thread that holds the GIL while the OS has it waiting for a core stalls every other thread.

    python bench/companion_loop.py [--seconds 60] [--speedup 5] [--sim thread,process]
        [--kinds fly,learn,ppo-busy] [--load 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, PPOConfig, RolloutBuffer
from companion.core.step import load_policy, make_policy
from companion.onboard.agent import Agent, FlyOptions
from companion.onboard.learner import OnboardLearner
from companion.onboard.link import MavlinkLink
from missions import Mission, load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

CHECKPOINT = Path(__file__).parent.parent / "tests" / "data" / "quick_frl_rules.safetensors"


def _policy(mission: Mission) -> ActorCritic:
    return load_policy(CHECKPOINT, mission)[0]


class _TimedLearner(OnboardLearner):
    """The real ``OnboardLearner``, noting (wall) when each update went out and when the
    control loop took its result in: the spans whose setpoints the learner could delay."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.spans: list[tuple[float, float]] = []
        self._since: float | None = None

    def next_state(
        self, state: np.ndarray, *, reward: float, collided: bool, arrived: bool
    ) -> None:
        was = self.updating
        super().next_state(state, reward=reward, collided=collided, arrived=arrived)
        if self.updating and not was:
            self._since = time.monotonic()

    def poll(self) -> None:
        updates = self.updates
        super().poll()
        if self.updates > updates and self._since is not None:
            self.spans.append((self._since, time.monotonic()))
            self._since = None


def _during(sent: np.ndarray, spans: list[tuple[float, float]], after_s: float) -> np.ndarray:
    """Which setpoint intervals (ending at sent[1:]) end inside a span or ``after_s`` past it."""
    ends = sent[1:]
    hit = np.zeros(ends.size, bool)
    for start, stop in spans:
        hit |= (ends >= start) & (ends <= stop + after_s)
    return hit


def _busy_ppo(mission: Mission, obs_dim: int, stop: threading.Event, counts: list[int]) -> None:
    policy = make_policy(mission, 1, obs_dim, seed=1)
    cfg = PPOConfig.from_learning(mission.learning)
    ppo = PPO(policy, cfg, seed=1)
    rng = np.random.default_rng(0)
    buf = RolloutBuffer(mission.learning.horizon, 1, obs_dim)
    for _ in range(mission.learning.horizon):
        buf.add(
            rng.normal(size=(1, obs_dim)).astype(np.float32),
            rng.integers(0, 27, size=1),
            np.full(1, -3.3, np.float32),
            np.zeros(1, np.float32),
            rng.normal(size=1).astype(np.float32),
            np.zeros(1, bool),
            np.ones(1, bool),
        )
    batch = buf.batch(np.zeros(1), cfg)
    while not stop.is_set():
        ppo.update(batch)
        counts[0] += 1


def host_jitter(seconds: float, period_s: float = 0.01) -> dict[str, float]:
    """How late a bare ``time.sleep(period_s)`` loop wakes on this host, nothing else
    running: the floor under any setpoint jitter measured here (ms)."""
    late = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t = time.monotonic()
        time.sleep(period_s)
        late.append((time.monotonic() - t - period_s) * 1000.0)
    a = np.array(late)
    return {
        "wakeups": int(a.size),
        "oversleep_ms_p50": float(np.percentile(a, 50)),
        "oversleep_ms_p99": float(np.percentile(a, 99)),
        "oversleep_ms_max": float(a.max()),
        "over_50ms": int((a > 50).sum()),
    }


def _sim_process(base: int, speedup: float) -> subprocess.Popen[str]:
    """``sim-vehicle`` in its own process, the vehicle of ``fly``'s thread server."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_vehicle", "--mission", "quick", "-n", "1", "--flavour",
         "px4", "--speedup", str(speedup), "--base-port", "off", "--udp-port", str(base),
         "--udp-server-port", "off", "--seed", "3"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    if not proc.stdout.readline().startswith("sim-vehicle:"):  # printed once serving
        proc.kill()
        raise RuntimeError("sim-vehicle did not start")
    return proc


def _sim_thread(mission: Mission, base: int, speedup: float) -> MavlinkServer:
    """The simulator on a thread of this process (``--sim thread``), the vehicle of ``fly``."""
    server = MavlinkServer(
        mission,
        n_vehicles=1,
        flavour="px4",
        speedup=speedup,
        ports=PortPlan(tcp_base=None, udp_client_base=base, udp_server_base=None),
        seed=3,
    )
    server.start()
    return server


def fly(kind: str, seconds: float, speedup: float, sim: str = "thread") -> dict[str, Any]:
    mission = load_mission(
        "quick",
        {
            "safety.separation_rule": True,
            "safety.obstacle_rule": True,
            "episode.arrival_concentration": 1e9,
        },
    )
    base = free_base(1, 1)
    proc = _sim_process(base, speedup) if sim == "process" else None
    server = _sim_thread(mission, base, speedup) if sim != "process" else None
    policy = _policy(mission)
    checkpoint = Path(tempfile.mkdtemp(prefix="companion-loop-")) / "learned.safetensors"
    learner = _TimedLearner(policy, mission, checkpoint=checkpoint) if kind == "learn" else None
    stop, counts = threading.Event(), [0]
    busy = None
    if kind == "ppo-busy":
        busy = threading.Thread(target=_busy_ppo, args=(mission, policy.obs_dim, stop, counts))
        busy.start()
    link = MavlinkLink(f"udpin:127.0.0.1:{base}", mission)
    options = FlyOptions(
        decision_period_s=mission.episode.decision_period,
        takeoff_altitude=mission.swarm.start_altitude,
        time_limit_s=seconds,
        end="hold",
    )
    try:
        agent = Agent(link, mission, options, policy=policy, learner=learner)
        summary = agent.run()
        sent = np.array(agent._shared.sent_wall)
    finally:
        stop.set()
        if busy is not None:
            busy.join()
        if learner is not None:
            learner.close()
        link.close()
        if server is not None:
            server.stop()
        if proc is not None:
            proc.terminate()
            proc.wait(10)
        shutil.rmtree(checkpoint.parent, ignore_errors=True)
    gaps = np.diff(sent) * speedup  # vehicle seconds between setpoints
    period_s = 1.0 / (options.setpoint_rate_hz * speedup)
    jitter_ms = np.abs(np.diff(sent) - period_s) * 1e3
    if learner is not None:
        during = _during(sent, learner.spans, 2 * period_s)
    else:
        during = np.full(jitter_ms.size, kind == "ppo-busy")
    near, far = jitter_ms[during], jitter_ms[~during]
    lat = np.array(agent._decision_lag_ms)
    return {
        "decisions": int(lat.size),
        "decision_latency_ms_p50": float(np.percentile(lat, 50)),
        "decision_latency_ms_p99": float(np.percentile(lat, 99)),
        "setpoint_rate_hz": summary["setpoint_rate_hz"],
        "setpoint_jitter_ms_p99": summary["setpoint_jitter_ms_p99"],
        "setpoint_jitter_ms_max": float(jitter_ms.max()),
        "setpoint_intervals_over_10ms_off": int((jitter_ms > 10.0).sum()),
        "max_setpoint_gap_vehicle_s": float(gaps.max()),
        "ppo_updates": (learner.updates if learner else 0) + counts[0],
        "update_ms_p50": float(np.median(learner.update_ms))
        if learner and learner.updates
        else None,
        "intervals_during_updates": int(near.size),
        "jitter_during_updates_ms_p50": float(np.percentile(near, 50)) if near.size else None,
        "jitter_during_updates_ms_p99": float(np.percentile(near, 99)) if near.size else None,
        "jitter_during_updates_ms_max": float(near.max()) if near.size else None,
        "jitter_outside_updates_ms_p99": float(np.percentile(far, 99)) if far.size else None,
        "end_reason": summary["end_reason"],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="vehicle seconds per flight")
    p.add_argument("--speedup", type=float, default=5.0)
    p.add_argument(
        "--sim", default="thread", help="where the simulator runs: thread, process or both"
    )
    p.add_argument(
        "--host-seconds", type=float, default=20.0, help="wall seconds of the bare sleep loop"
    )
    p.add_argument(
        "--kinds",
        default="fly,learn,ppo-busy",
        help="the flights, in order, of fly, learn, ppo-busy; one named twice flies twice",
    )
    p.add_argument(
        "--load",
        type=int,
        default=0,
        help="busy-looping processes beside every flight and the host loop (other work on "
        "the companion computer; 0: none)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    sims = args.sim.split(",")
    if not set(sims) <= {"thread", "process"}:
        p.error(f"--sim: expected thread, process or thread,process, got {args.sim}")
    kinds = args.kinds.split(",")
    if not set(kinds) <= {"fly", "learn", "ppo-busy"}:
        p.error(f"--kinds: expected fly, learn or ppo-busy (repeatable), got {args.kinds}")
    torch.set_num_threads(1)
    runs = []  # (name, sim, kind); a kind named again flies again, as kind#2, ...
    for sim in sims:
        for i, kind in enumerate(kinds):
            n = kinds[: i + 1].count(kind)
            name = kind if sims == ["thread"] else f"{kind}@{sim}"
            runs.append((name if n == 1 else f"{name}#{n}", sim, kind))
    burners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)
    ]
    try:
        report: dict[str, Any] = {
            name: fly(kind, args.seconds, args.speedup, sim) for name, sim, kind in runs
        }
        report["host"] = host_jitter(args.host_seconds)
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
    report["settings"] = {
        "seconds": args.seconds,
        "speedup": args.speedup,
        "sim": sims,
        "load": args.load,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{'run':<16} {'decisions':>9} {'lat p50 ms':>10} {'lat p99 ms':>10} {'rate Hz':>8} "
          f"{'jitter p99 ms':>13} {'jitter max ms':>13} {'>10 ms':>6} {'max gap s':>9} "
          f"{'PPO updates':>11} {'during upd: n':>13} {'max ms':>7}")  # fmt: skip
    for name, r in report.items():
        if name in ("settings", "host"):
            continue
        print(
            f"{name:<16} {r['decisions']:>9} {r['decision_latency_ms_p50']:>10.2f} "
            f"{r['decision_latency_ms_p99']:>10.2f} {r['setpoint_rate_hz']:>8.2f} "
            f"{r['setpoint_jitter_ms_p99']:>13.2f} {r['setpoint_jitter_ms_max']:>13.2f} "
            f"{r['setpoint_intervals_over_10ms_off']:>6} {r['max_setpoint_gap_vehicle_s']:>9.3f} "
            f"{r['ppo_updates']:>11} {r['intervals_during_updates']:>13} "
            f"{r['jitter_during_updates_ms_max'] or 0.0:>7.2f}"
        )
    h = report["host"]
    print(
        f"host: a bare 10 ms sleep loop ({h['wakeups']} wakeups) oversleeps p50 "
        f"{h['oversleep_ms_p50']:.2f} ms, p99 {h['oversleep_ms_p99']:.2f} ms, max "
        f"{h['oversleep_ms_max']:.1f} ms, {h['over_50ms']} times over 50 ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
