"""How big a live swarm this machine carries: ``companion swarm`` on the bundled simulator,
every companion its own process, learning and federating as in a real run.

Two ladders, one short run (``--episodes``) per rung:

- UAVs at speedup 1: the largest N for which every companion kept at least 5 setpoints
  per vehicle second (the floor under PX4's and ArduPilot's offboard timeouts) in every
  episode;
- speedup with 3 UAVs: the largest speedup at which they still did.

A rung's figure is each companion's ``setpoint_rate_hz`` (its flight summary, measured on
the vehicle's clock), the lowest over companions and episodes, and the run's wall time.

    .venv/bin/python bench/swarm_scale.py --json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FLOOR_HZ = 5.0


def rung(n: int, speedup: float, episodes: int, mission: str, timeout: float) -> dict[str, Any]:
    """One short swarm run; the lowest setpoint rate any companion kept."""
    with tempfile.TemporaryDirectory(prefix="swarm-scale-") as tmp:
        out = Path(tmp) / "run"
        argv = [
            sys.executable, "-m", "companion.cli", "swarm", "--mission", mission,
            "-n", str(n), "--episodes", str(episodes), "--speedup", f"{speedup:g}",
            "--out", str(out), "--no-page", "--no-progress",
        ]  # fmt: skip
        t0 = time.monotonic()
        try:
            proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            rc = None
        wall = time.monotonic() - t0
        rates = []
        for log in sorted((out / "logs").glob("uav*.log")):
            for line in log.read_text().splitlines():
                if line.startswith('{"wall_s"') and '"event": "summary"' in line:
                    rates.append(float(json.loads(line)["setpoint_rate_hz"]))
        complete = len(rates) >= n * episodes
        low = min(rates) if rates else 0.0
        return {
            "uavs": n,
            "speedup": speedup,
            "exit": rc,
            "flights": len(rates),
            "min_setpoint_hz": round(low, 2),
            "wall_s": round(wall, 1),
            "ok": rc == 0 and complete and low >= FLOOR_HZ,
        }


def ladder(
    values: list[float], make: Any, progress: bool
) -> tuple[list[dict[str, Any]], float | None]:
    """Climb until a rung fails; (every rung, the last value that passed)."""
    rows, best = [], None
    for value in values:
        row = make(value)
        rows.append(row)
        if progress:
            print(json.dumps(row), file=sys.stderr, flush=True)
        if not row["ok"]:
            break
        best = value
    return rows, best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mission", default="quick")
    p.add_argument("--episodes", type=int, default=1, help="episodes per rung")
    p.add_argument("--uavs", type=int, nargs="+", default=[2, 4, 8, 12, 16, 20, 24, 32])
    p.add_argument("--speedups", type=float, nargs="+", default=[1, 2, 5, 10, 20, 40])
    p.add_argument("--timeout", type=float, default=600.0, help="wall seconds per rung")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = p.parse_args(argv)
    uav_rows, max_uavs = ladder(
        [float(n) for n in args.uavs],
        lambda n: rung(int(n), 1.0, args.episodes, args.mission, args.timeout),
        progress=True,
    )
    speed_rows, max_speedup = ladder(
        args.speedups,
        lambda s: rung(3, s, args.episodes, args.mission, args.timeout),
        progress=True,
    )
    result = {
        "mission": args.mission,
        "floor_setpoint_hz": FLOOR_HZ,
        "max_uavs_at_speedup_1": None if max_uavs is None else int(max_uavs),
        "max_speedup_with_3": max_speedup,
        "uav_ladder": uav_rows,
        "speedup_ladder": speed_rows,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"largest swarm at speedup 1: {result['max_uavs_at_speedup_1']} UAVs")
        print(f"largest speedup with 3 UAVs: {max_speedup}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
