"""The live companion's control loop: decision latency and setpoint jitter, with and without
PPO running beside it.

Each configuration flies the same vehicle (sim_vehicle, PX4 flavour, PX4-style UDP link on
loopback, in this process) with the same trained checkpoint for the same vehicle time,
side by side in one run:

- ``fly``: the checkpoint, greedy, no learning;
- ``learn``: the same, learning on board (``OnboardLearner``: a PPO update every
  ``learning.horizon`` decisions on a worker thread);
- ``ppo-busy``: no learning, but a thread runs PPO updates back to back on a synthetic
  batch for the whole flight (the worst case for the control loop).

Decision latency: from the arrival of the position a decision used to its setpoint leaving
(wall ms). Jitter: |interval - target| between streamed setpoints (wall ms, p99). The
arrival test is switched off (arrival_concentration huge) so that every flight lasts the
whole time. Both threads share the GIL with the simulator in the same process, so this is
an upper bound for a companion whose autopilot is another machine.

    python bench/companion_loop.py [--seconds 60] [--speedup 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.agent import Agent, FlyOptions
from companion.link import MavlinkLink
from companion.onboard import OnboardLearner
from companion.policy import ActorCritic
from companion.ppo import PPO, PPOConfig, RolloutBuffer
from companion.train import make_policy
from companion.weights import load_checkpoint
from missions import Mission, load_mission
from sim_vehicle.mavlink import MavlinkServer, PortPlan, free_base

CHECKPOINT = Path(__file__).parent.parent / "tests" / "data" / "quick_frl_rules.safetensors"


def _policy(mission: Mission) -> ActorCritic:
    weights, meta = load_checkpoint(CHECKPOINT)
    policy = make_policy(mission, 1, int(meta["obs_dim"]), seed=0)
    policy.set_weights(0, weights)
    return policy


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


def fly(kind: str, seconds: float, speedup: float) -> dict[str, Any]:
    mission = load_mission(
        "quick",
        {
            "safety.separation_rule": True,
            "safety.obstacle_rule": True,
            "episode.arrival_concentration": 1e9,
        },
    )
    base = free_base(1, 1)
    server = MavlinkServer(
        mission,
        n_vehicles=1,
        flavour="px4",
        speedup=speedup,
        ports=PortPlan(tcp_base=None, udp_client_base=base, udp_server_base=None),
        seed=3,
    )
    server.start()
    policy = _policy(mission)
    learner = OnboardLearner(policy, mission) if kind == "learn" else None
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
        server.stop()
    gaps = np.diff(sent) * speedup  # vehicle seconds between setpoints
    lat = np.array(agent._decision_lag_ms)
    return {
        "decisions": int(lat.size),
        "decision_latency_ms_p50": float(np.percentile(lat, 50)),
        "decision_latency_ms_p99": float(np.percentile(lat, 99)),
        "setpoint_rate_hz": summary["setpoint_rate_hz"],
        "setpoint_jitter_ms_p99": summary["setpoint_jitter_ms_p99"],
        "max_setpoint_gap_vehicle_s": float(gaps.max()),
        "ppo_updates": (learner.updates if learner else 0) + counts[0],
        "end_reason": summary["end_reason"],
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="vehicle seconds per flight")
    p.add_argument("--speedup", type=float, default=5.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    report = {kind: fly(kind, args.seconds, args.speedup) for kind in ("fly", "learn", "ppo-busy")}
    report["settings"] = {"seconds": args.seconds, "speedup": args.speedup}  # type: ignore[assignment]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{'run':<9} {'decisions':>9} {'lat p50 ms':>10} {'lat p99 ms':>10} {'rate Hz':>8} "
          f"{'jitter p99 ms':>13} {'max gap s':>9} {'PPO updates':>11}")  # fmt: skip
    for kind in ("fly", "learn", "ppo-busy"):
        r = report[kind]
        print(
            f"{kind:<9} {r['decisions']:>9} {r['decision_latency_ms_p50']:>10.2f} "
            f"{r['decision_latency_ms_p99']:>10.2f} {r['setpoint_rate_hz']:>8.2f} "
            f"{r['setpoint_jitter_ms_p99']:>13.2f} {r['max_setpoint_gap_vehicle_s']:>9.3f} "
            f"{r['ppo_updates']:>11}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
