"""Agent-steps per second of the batched PPO trainer against the per-agent loop.

Both run the learner's whole work per environment step at the paper's Table 3 settings
(actor and critic 16-256-256-256, horizon 20, minibatch 5, 4 epochs, Adam 3e-4): one policy
decision for every agent, and every horizon the PPO update. Observations and rewards are
synthetic, so the numbers are the learner's alone (``--with-env`` adds the real simulator
of the paper mission to both sides). Each row is measured side by side in one run.

With minibatch 5, every environment step costs almost one optimizer step over all 279k
weights of every agent, so the trainer is bound by memory traffic: the script measures
this machine's copy bandwidth and prints the bound that follows from the bytes each
agent-step must move (its decision, and 4/5 of an optimizer step).

    python bench/train_throughput.py [--agents 1 4 16 64] [--updates 3] [--json]

``--baseline DIR`` measures instead this checkout's batched trainer against another
checkout's (a ``git worktree`` of the commit before a change, say), interleaved, each run in
a fresh process of its own (no per-agent loop). Rows get ``this``, ``baseline``,
``of_baseline`` (best against best) and ``pair_ratio_median`` (the median ratio of
back-to-back pairs).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, PPOConfig, RolloutBuffer
from companion.offline.ppo_reference import PerAgentLoop

OBS_DIM, N_ACTIONS, HIDDEN = 16, 27, (256, 256, 256)
# Bytes one optimizer step moves per float32 weight: the forward pass reads it (4); backward
# reads it for the input gradient and writes its gradient once (8; the per-model clip comes
# from Gram matrices, not a pass over the gradient); fused Adam reads the weight, gradient
# and both moments and writes the weight and moments (28).
BYTES_PER_WEIGHT_OPT_STEP = 40
# Every environment step also reads every weight once for the policy's decision.
BYTES_PER_WEIGHT_DECISION = 4


def bytes_per_weight_per_agent_step(cfg: PPOConfig) -> float:
    """Memory traffic per weight per environment step: a decision, and epochs/minibatch of
    an optimizer step (each sample is seen ``epochs`` times, ``minibatch`` at a time)."""
    return BYTES_PER_WEIGHT_DECISION + BYTES_PER_WEIGHT_OPT_STEP * cfg.epochs / cfg.minibatch_size


def copy_bandwidth(n_bytes: int = 256 * 2**20, repeats: int = 5) -> float:
    """Bytes per second moved by a large memcpy (read + write counted)."""
    src = torch.ones(n_bytes // 4)
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        dst.copy_(src)
        best = min(best, time.perf_counter() - t0)
    return 2 * n_bytes / best


def run(
    act: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
    values: Callable[[np.ndarray], np.ndarray],
    update: Callable[..., object],
    n: int,
    cfg: PPOConfig,
    horizon: int,
    updates: int,
    env_step: Callable[[np.ndarray], None] | None,
) -> float:
    """Agent-steps per second over ``updates`` horizons (after one warm-up horizon)."""
    rng = np.random.default_rng(0)
    buf = RolloutBuffer(horizon, n, OBS_DIM)
    valid = np.ones(n, dtype=bool)
    steps, t0 = 0, 0.0
    for u in range(updates + 1):
        if u == 1:
            steps, t0 = 0, time.perf_counter()
        buf.reset()
        for _ in range(horizon):
            obs = rng.standard_normal((n, OBS_DIM)).astype(np.float32)
            a, lp, v = act(obs)
            if env_step is not None:
                env_step(a)
            buf.add(obs, a, lp, v, rng.standard_normal(n), rng.random(n) < 0.02, valid)
            steps += n
        update(buf.batch(values(obs), cfg))
    return steps / (time.perf_counter() - t0)


def batched_rate(n: int, updates: int, with_env: bool) -> float:
    """Agent-steps per second of this process's ``companion`` batched trainer, n agents."""
    cfg = PPOConfig()
    policy = ActorCritic(n, OBS_DIM, N_ACTIONS, HIDDEN, HIDDEN, seed=0)
    learner = PPO(policy, cfg)
    gen = torch.Generator().manual_seed(0)
    act = functools.partial(policy.act, generator=gen)
    env = _env(n) if with_env else None
    return run(act, policy.values, learner.update, n, cfg, 20, updates, env)


_CHILD = (
    "import sys; root, here = sys.argv[1:3]; sys.path[:0] = [root, here]; "
    "import torch; torch.set_num_threads(int(sys.argv[6])); import train_throughput as b; "
    "print(b.batched_rate(int(sys.argv[3]), int(sys.argv[4]), sys.argv[5] == '1'))"
)


def rate_in_checkout(root: Path, n: int, updates: int, with_env: bool, threads: int) -> float:
    """:func:`batched_rate` in a fresh process that imports ``companion`` from ``root``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), str(Path(__file__).resolve().parent),
         str(n), str(updates), "1" if with_env else "0", str(threads)],
        check=True, capture_output=True, text=True, env=env, cwd=root,
    )  # fmt: skip
    return float(out.stdout.strip().splitlines()[-1])


def compare(args: argparse.Namespace) -> int:
    """This checkout's batched trainer against ``--baseline``'s, interleaved."""
    here = Path(__file__).resolve().parent.parent
    rows = []
    for n in args.agents:
        rates: dict[str, list[float]] = {"this": [], "baseline": []}
        for _ in range(args.repeats):  # interleaved, so a burst of load hits both sides
            for side, root in (("baseline", args.baseline), ("this", here)):
                rates[side].append(
                    rate_in_checkout(root, n, args.updates, args.with_env, args.threads)
                )
        best = {side: max(r) for side, r in rates.items()}
        rows.append(
            {
                "agents": n,
                "this": round(best["this"], 1),
                "baseline": round(best["baseline"], 1),
                "of_baseline": round(best["this"] / best["baseline"], 3),
                # Each repeat's two runs are back to back: the median of their ratios
                # holds up better than the best of each against load that comes and goes.
                "pair_ratio_median": round(
                    float(np.median(np.divide(rates["this"], rates["baseline"]))), 3
                ),
                "this_all": [round(r, 1) for r in rates["this"]],
                "baseline_all": [round(r, 1) for r in rates["baseline"]],
            }
        )
        if not args.json:
            r = rows[-1]
            print(
                f"{n:>4} agents: this {r['this']:>8.1f}  baseline {r['baseline']:>8.1f}  "
                f"({r['of_baseline']:.3f}x)",
                flush=True,
            )
    result = {
        "unit": "agent-steps/s",
        "threads": args.threads,
        "with_env": args.with_env,
        "baseline": str(args.baseline),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(result))
    return 0


def main() -> int:
    args = _parser().parse_args()
    torch.set_num_threads(args.threads)
    if args.baseline is not None:
        return compare(args)
    return against_loop(args)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--updates", type=int, default=3, help="horizons timed per measurement")
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="measurements per side, interleaved; the best of each is reported",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--with-env", action="store_true", help="step the real simulator too")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--baseline",
        type=Path,
        metavar="DIR",
        help="another checkout: its batched trainer against this one's (no per-agent loop)",
    )
    return p


def against_loop(args: argparse.Namespace) -> int:
    """The batched trainer against the per-agent loop, with the memory-traffic bound."""
    cfg = PPOConfig()
    horizon = 20
    bandwidth = copy_bandwidth()
    rows = []
    for n in args.agents:
        rows.append(loop_row(n, args, cfg, horizon, bandwidth))
        if not args.json:
            r = rows[-1]
            print(
                f"{n:>4} agents: batched {r['batched']:>8.1f}  loop {r['loop']:>8.1f}  "
                f"ratio {r['ratio']:>5.2f}x  memory bound {r['memory_bound']:>8.1f}  "
                f"({r['batched_of_bound']:.0%} of it)",
                flush=True,
            )
    result = {
        "unit": "agent-steps/s",
        "threads": args.threads,
        "with_env": args.with_env,
        "copy_bandwidth_gb_s": round(bandwidth / 1e9, 2),
        "bytes_per_weight_per_agent_step": bytes_per_weight_per_agent_step(cfg),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"bound: {bytes_per_weight_per_agent_step(cfg):.0f} B per weight per agent-step "
            f"(a decision and {cfg.epochs}/{cfg.minibatch_size} of an optimizer step) at the "
            f"measured copy bandwidth {bandwidth / 1e9:.1f} GB/s"
        )
    return 0


def loop_row(
    n: int, args: argparse.Namespace, cfg: PPOConfig, horizon: int, bandwidth: float
) -> dict[str, float]:
    """One row of :func:`against_loop`: ``n`` agents, both sides measured interleaved."""
    batched = ActorCritic(n, OBS_DIM, N_ACTIONS, HIDDEN, HIDDEN, seed=0)
    loop = PerAgentLoop.copy_of(batched, cfg)
    learner = PPO(batched, cfg)
    gen = torch.Generator().manual_seed(0)
    env_b = _env(n) if args.with_env else None
    env_l = _env(n) if args.with_env else None
    rates_b, rates_l = [], []
    for _ in range(args.repeats):  # interleaved, so a burst of load hits both sides
        rates_b.append(
            run(
                functools.partial(batched.act, generator=gen),
                batched.values,
                learner.update,
                n,
                cfg,
                horizon,
                args.updates,
                env_b,
            )
        )
        rates_l.append(
            run(
                functools.partial(loop.act, generator=gen),
                loop.values,
                loop.update,
                n,
                cfg,
                horizon,
                args.updates,
                env_l,
            )
        )
    rate_b, rate_l = max(rates_b), max(rates_l)
    weights = batched.n_parameters_per_agent() * n
    bound = bandwidth / (bytes_per_weight_per_agent_step(cfg) * weights) * n
    return {
        "agents": n,
        "batched": round(rate_b, 1),
        "loop": round(rate_l, 1),
        "ratio": round(rate_b / rate_l, 2),
        "memory_bound": round(bound, 1),
        "batched_of_bound": round(rate_b / bound, 3),
    }


def _env(n: int) -> Callable[[np.ndarray], None]:
    from companion.core.actions import velocity_setpoints
    from missions import load_mission
    from sim_vehicle import Swarm

    mission = load_mission("paper_gas_search")
    swarm = Swarm(mission, np.random.default_rng(0), n_agents=n)
    swarm.reset()
    state = {"t": 0}

    def step(actions: np.ndarray) -> None:
        swarm.step(velocity_setpoints(actions, mission.episode.speed))
        state["t"] += 1
        if state["t"] % mission.episode.max_steps == 0:
            swarm.reset()

    return step


if __name__ == "__main__":
    sys.exit(main())
