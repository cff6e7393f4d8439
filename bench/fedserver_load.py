"""Load on the federation server, and what each wire format costs and changes.

In one run, with the paper's model (actor and critic 16-256-256-256, 279k float32 weights):

1. bytes per update in each wire format (``f32`` safetensors, ``f16z`` float16 + byte
   shuffle + zstd), and the encode and decode time of each;
2. the accuracy effect of ``f16z``: the largest weight error, how often the greedy action
   changes on states from real flights, and the success rate of the same trained model
   flown on the same unseen maps with f32 and with f16z weights;
3. aggregation time (the server's own ``aggregate``) for 10 and 100 clients, per strategy;
4. uploads per second a real ``fedserver serve`` process sustains on loopback (async mode,
   no aggregation in the way), with C concurrent clients, per wire format. Clients and
   server share this machine's cores, so this is a floor for a dedicated ground station.

    python bench/fedserver_load.py [--model CKPT] [--seconds 10] [--clients 4] [--json]

Without ``--model`` a model is trained first (FRL, paper mission, 200 episodes).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.evaluate import evaluate, model_policy
from companion.flight import Flight
from companion.policy import ActorCritic
from companion.train import make_policy, train
from companion.weights import load_checkpoint
from fedserver.client import FedClient
from fedserver.codec import save_file
from fedserver.local import LocalServer
from fedserver.strategy import STRATEGIES, aggregate
from fedserver.wire import decode_wire, encode_wire
from missions import load_mission
from sim_vehicle import Swarm

RULES = {"safety.separation_rule": True, "safety.obstacle_rule": True}


def _time(fn: Any, repeat: int) -> float:
    """Median seconds of ``fn()`` over ``repeat`` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def wire_sizes(model: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for fmt in ("f32", "f16z"):
        body = encode_wire(model, fmt)  # type: ignore[arg-type]
        out[fmt] = {
            "bytes": len(body),
            "encode_ms": 1e3 * _time(lambda f=fmt: encode_wire(model, f), 20),  # type: ignore[misc]
            "decode_ms": 1e3
            * _time(lambda f=fmt, b=body: decode_wire(b, f, max_bytes=1 << 28), 20),  # type: ignore[misc]
        }
    out["f32_over_f16z"] = out["f32"]["bytes"] / out["f16z"]["bytes"]
    return out


def accuracy(model_path: Path, episodes: int) -> dict[str, Any]:
    weights, meta = load_checkpoint(model_path)
    mission = load_mission("paper_gas_search", {**RULES, "learning.state": meta["state"]})
    obs_dim = int(meta["obs_dim"])
    f16 = decode_wire(encode_wire(weights, "f16z"), "f16z", max_bytes=1 << 28)
    rel = max(
        float(np.max(np.abs(f16[k] - v) / np.maximum(np.abs(v), 1e-30))) for k, v in weights.items()
    )
    policies: dict[str, ActorCritic] = {}
    for label, w in (("f32", weights), ("f16z", f16)):
        policy = make_policy(mission, 1, obs_dim, seed=0)
        policy.set_weights(0, w)
        policies[label] = policy
    # States from real flights of the f32 policy.
    rng = np.random.default_rng(7)
    flight = Flight(mission, Swarm(mission, rng), arrival="onboard")
    gen = torch.Generator().manual_seed(0)
    states = []
    for _ in range(20):
        obs = flight.start()
        over = False
        while not over:
            states.append(obs)
            out = flight.step(policies["f32"].act(obs, gen, greedy=True)[0])
            obs, over = out.obs, out.episode_over
    batch = np.concatenate(states)
    greedy = {k: p.act(batch, gen, greedy=True)[0] for k, p in policies.items()}
    success = {
        k: evaluate(mission, model_policy(p), episodes=episodes, seed=3).summary["success_rate"]
        for k, p in policies.items()
    }
    return {
        "max_relative_weight_error": rel,
        "states": int(batch.shape[0]),
        "greedy_action_agreement": float(np.mean(greedy["f32"] == greedy["f16z"])),
        "success_rate": success,
        "eval_episodes": episodes,
    }


def aggregation(model: dict[str, np.ndarray]) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {}
    for n in (10, 100):
        updates = [
            (
                {k: v + rng.normal(0, 1e-3, v.shape).astype(np.float32) for k, v in model.items()},
                1.0 + i,
            )
            for i in range(n)
        ]
        out[str(n)] = {
            s: 1e3 * _time(lambda s=s, u=updates: aggregate(s, u), 3 if n == 100 else 5)  # type: ignore[misc]
            for s in STRATEGIES
        }
    return out


def _uploader(
    url: str, i: int, fmt: str, local: dict[str, np.ndarray], stop: float, counts: list[int]
) -> None:
    with FedClient(url, f"uav{i + 1}", wire=fmt) as client:  # type: ignore[arg-type]
        while time.monotonic() < stop:
            client.upload(local, base_version=0, experience=1.0)
            counts[i] += 1


def upload_rate(model: dict[str, np.ndarray], seconds: float, n_clients: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        init = Path(tmp) / "init.safetensors"
        save_file(init, model)
        for fmt in ("f32", "f16z"):
            server = LocalServer(
                Path(tmp) / f"state-{fmt}",
                init_model=init,
                clients=n_clients,
                overrides=[
                    "federation.server.mode=async",
                    "federation.server.async_buffer=1000000",
                ],
            ).start()
            try:
                counts = [0] * n_clients
                local = {k: v + np.float32(1e-3) for k, v in model.items()}
                stop = time.monotonic() + seconds

                threads = [
                    threading.Thread(
                        target=_uploader, args=(server.url, i, fmt, local, stop, counts)
                    )
                    for i in range(n_clients)
                ]
                t0 = time.perf_counter()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                elapsed = time.perf_counter() - t0
                accepted = FedClient(server.url, "uav1").status()["accepted"]
            finally:
                server.stop()
            out[fmt] = {
                "uploads": sum(counts),
                "accepted": accepted,
                "seconds": elapsed,
                "uploads_per_s": sum(counts) / elapsed,
            }
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, help="a trained checkpoint (default: train one)")
    p.add_argument("--seconds", type=float, default=10.0, help="per upload-rate measurement")
    p.add_argument("--clients", type=int, default=4, help="concurrent uploading clients")
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    model_path = args.model
    tmp = None
    if model_path is None:
        tmp = tempfile.TemporaryDirectory()
        mission = load_mission("paper_gas_search", RULES)
        print("training a model (FRL, 200 episodes)...", file=sys.stderr)
        model_path = train(
            mission, episodes=200, seed=0, out_dir=Path(tmp.name), progress=False
        ).model_path
    weights, _ = load_checkpoint(model_path)
    report = {
        "model": str(args.model) if args.model else "trained here: FRL, 200 episodes",
        "weights": int(sum(v.size for v in weights.values())),
        "wire": wire_sizes(weights),
        "accuracy": accuracy(model_path, args.eval_episodes),
        "aggregation_ms": aggregation(weights),
        "upload_rate": upload_rate(weights, args.seconds, args.clients),
        "clients": args.clients,
    }
    if tmp is not None:
        tmp.cleanup()
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    w, a = report["wire"], report["accuracy"]
    print(f"paper model: {report['weights']} weights")
    for fmt in ("f32", "f16z"):
        print(
            f"  {fmt:>4}: {w[fmt]['bytes']:>8} B per update, encode {w[fmt]['encode_ms']:.2f} ms, "
            f"decode {w[fmt]['decode_ms']:.2f} ms"
        )
    print(f"  f32 / f16z size: {w['f32_over_f16z']:.2f}x")
    print(
        f"f16z accuracy: max relative weight error {a['max_relative_weight_error']:.2e}; greedy "
        f"action agreement {a['greedy_action_agreement']:.4f} on {a['states']} flight states; "
        f"success f32 {a['success_rate']['f32']:.3f}, f16z {a['success_rate']['f16z']:.3f} "
        f"({a['eval_episodes']} unseen maps)"
    )
    for n, row in report["aggregation_ms"].items():
        print(
            f"aggregation, {n:>3} clients: " + ", ".join(f"{s} {t:.1f} ms" for s, t in row.items())
        )
    for fmt, row in report["upload_rate"].items():
        print(
            f"uploads sustained ({args.clients} clients, {fmt}): {row['uploads_per_s']:.1f}/s "
            f"({row['accepted']} accepted in {row['seconds']:.1f} s)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
