"""Decision steps per second of a search flight: the guided state's infotaxis, the
likelihood arrival test and the simulator, as training and evaluation fly them.

Each episode is a :class:`~companion.offline.flight.Flight` of the mission (a new map every
episode, its training arrival test) whose UAVs fly the moves the guided state's own
infotaxis makes (no network: what a warm start's demonstrations fly). On the intermittent
plume these parts, not the PPO update, are most of a training run's time. The rate is
decision steps (all UAVs together) per second; the shares are the step time spent in each
part, timed around its calls.

    python bench/search_flight.py [--mission intermittent_plume] [--episodes 6] [--json]

``--baseline DIR`` measures instead this checkout's flight against another checkout's (a
``git worktree`` of the commit before a change, say) on the same episodes, interleaved,
each run in a fresh process of its own. The rows get ``this``, ``baseline``,
``of_baseline`` (best against best) and ``pair_ratio_median`` (the median ratio of
back-to-back pairs), and each side's success: the two fly the same maps, their moves the same
up to rounding, which a long episode can carry apart.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def fly(mission_name: str, episodes: int, seed: int, timed: bool) -> dict[str, Any]:
    """Fly ``episodes`` episodes of ``mission_name``; steps per second, the share of step
    time in each part (``timed``) and the UAVs' success."""
    from companion.core.infotaxis import GuidedBelief
    from companion.core.likelihood_arrival import LikelihoodArrival
    from companion.offline.flight import Flight
    from missions import load_mission
    from sim_vehicle import Swarm

    mission = load_mission(mission_name, {"world.map_change_period": 1})
    spent: dict[str, float] = defaultdict(float)
    if timed:
        for name, owner, method in (
            ("infotaxis", GuidedBelief, "update"),
            ("likelihood_test", LikelihoodArrival, "update"),
            ("simulator", Swarm, "step"),
        ):
            setattr(owner, method, _timed(getattr(owner, method), name, spent))
    swarm = Swarm(mission, np.random.default_rng(seed))
    flight = Flight(mission, swarm, arrival=mission.learning.train_arrival)
    steps, successes = 0, []
    start = time.perf_counter()
    for _ in range(episodes):
        flight.start()
        guided = flight.belief
        if not isinstance(guided, GuidedBelief):
            raise SystemExit(f"search_flight: {mission_name} does not use the guided state")
        over = False
        while not over:
            over = flight.step(guided.moves.copy()).episode_over
            steps += 1
        successes.append(flight.success())
    elapsed = time.perf_counter() - start
    return {
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "shares": {name: round(t / elapsed, 3) for name, t in spent.items()},
        "success": float(np.concatenate(successes).mean()),
    }


def _timed(fn: Callable[..., Any], name: str, spent: dict[str, float]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[name] += time.perf_counter() - t0

    return wrapper


_CHILD = (
    "import sys, json; root, here = sys.argv[1:3]; sys.path[:0] = [root, here]; "
    "import search_flight as b; "
    "print(json.dumps(b.fly(sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), False)))"
)


def fly_in_checkout(root: Path, mission: str, episodes: int, seed: int) -> dict[str, Any]:
    """:func:`fly` in a fresh process that imports ``companion`` from ``root``."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), str(Path(__file__).resolve().parent),
         mission, str(episodes), str(seed)],
        check=True, capture_output=True, text=True, env=env, cwd=root,
    )  # fmt: skip
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def compare(args: argparse.Namespace) -> dict[str, Any]:
    """This checkout's flight against ``--baseline``'s, interleaved."""
    here = Path(__file__).resolve().parent.parent
    runs: dict[str, list[dict[str, Any]]] = {"this": [], "baseline": []}
    for _ in range(args.repeats):  # interleaved, so a burst of load hits both sides
        for side, root in (("baseline", args.baseline), ("this", here)):
            runs[side].append(fly_in_checkout(root, args.mission, args.episodes, args.seed))
    rates = {side: [r["steps_per_s"] for r in rs] for side, rs in runs.items()}
    best = {side: max(r) for side, r in rates.items()}
    return {
        "unit": "decision steps/s",
        "mission": args.mission,
        "episodes": args.episodes,
        "baseline": str(args.baseline),
        "this": round(best["this"], 2),
        "baseline_rate": round(best["baseline"], 2),
        "of_baseline": round(best["this"] / best["baseline"], 3),
        "pair_ratio_median": round(
            float(np.median(np.divide(rates["this"], rates["baseline"]))), 3
        ),
        "this_all": [round(r, 2) for r in rates["this"]],
        "baseline_all": [round(r, 2) for r in rates["baseline"]],
        "success": {side: rs[0]["success"] for side, rs in runs.items()},
        "steps": {side: rs[0]["steps"] for side, rs in runs.items()},
    }


def main() -> int:
    args = _parser().parse_args()
    if args.baseline is not None:
        result = compare(args)
        if not args.json:
            print(
                f"{args.mission}: this {result['this']:.2f} steps/s, baseline "
                f"{result['baseline_rate']:.2f} ({result['of_baseline']:.3f}x, pairs "
                f"{result['pair_ratio_median']:.3f}x); success {result['success']}"
            )
    else:
        result = {
            "unit": "decision steps/s",
            "mission": args.mission,
            "episodes": args.episodes,
            **fly(args.mission, args.episodes, args.seed, timed=True),
        }
        if not args.json:
            shares = ", ".join(f"{k} {v:.0%}" for k, v in result["shares"].items())
            print(
                f"{args.mission}: {result['steps_per_s']:.2f} steps/s over {result['steps']} "
                f"steps ({shares}); success {result['success']:.3f}"
            )
    if args.json:
        print(json.dumps(result))
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mission", default="intermittent_plume", help="a guided-state mission")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="with --baseline: runs per side, interleaved; the best of each is reported",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--baseline",
        type=Path,
        metavar="DIR",
        help="another checkout: its flight against this one's, on the same episodes",
    )
    return p


if __name__ == "__main__":
    sys.exit(main())
