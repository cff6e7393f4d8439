"""Load on the federation server, and what each wire format costs and changes.

In one run, with the paper's model (actor and critic 16-256-256-256, 279k float32 weights):

1. bytes per update in each wire format (``f32`` safetensors, ``f16z`` float16 + byte
   shuffle + zstd), and the encode and decode time of each;
2. the accuracy effect of ``f16z``: the largest weight error, how often the greedy action
   changes on states from real flights, and the success rate of the same trained model
   flown on the same unseen maps with f32 and with f16z weights;
3. aggregation time (the server's own ``aggregate``) for 10 and 100 clients, per strategy,
   over the round's stacked rows (what the server holds) and over a list of updates (the
   offline trainer), beside the floors measured in the same loop: one float32
   matrix-vector product of the stacked updates (for FedAvg) and one numpy sort of them
   along the client axis (for the median and the trimmed mean); the ratios are per
   repetition, then the median;
4. uploads per second a real ``fedserver serve`` process sustains on loopback (async mode,
   no aggregation in the way), with C concurrent clients, per wire format. Clients and
   server share this machine's cores, so this is a floor for a dedicated ground station;
5. ``--hostile``: the issue's hostile uploads in bursts of 40 and 80 at once (f16z bodies
   that inflate to 15.6 MB, zstd bombs, bodies of the model's size with lying headers,
   NaN, far-off and 1e308-experience updates, bodies held open), against a real server
   process with the paper's model: its peak resident memory (``VmHWM``, reset before each
   burst) against its idle figure, what each was answered, and that nothing was accepted.
   ``--server-command "PY -m fedserver"`` measures another checkout's server the same way.

    python bench/fedserver_load.py [--model CKPT] [--seconds 10] [--clients 4] [--json]
    python bench/fedserver_load.py --aggregation [--repeat 5] [--json]
    python bench/fedserver_load.py --hostile [--server-command CMD] [--json]

Without ``--model`` a model is trained first (FRL, paper mission, 200 episodes); the
``--aggregation`` and ``--hostile`` parts use an untrained model of the paper's shapes
(only its size matters there).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import safetensors.numpy
import torch
import zstandard

from companion.core.policy import ActorCritic
from companion.core.weights import load_checkpoint
from companion.offline.evaluate import evaluate, model_policy
from companion.offline.flight import Flight
from companion.offline.train import make_policy, train
from fedserver.client import FedClient
from fedserver.codec import checksum, encode, save_file
from fedserver.local import LocalServer
from fedserver.strategy import STRATEGIES, aggregate, stack
from fedserver.wire import MEDIA_TYPES, decode_wire, encode_wire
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


def aggregation(
    model: dict[str, np.ndarray], repeat: int = 5, baseline: Path | None = None
) -> dict[str, Any]:
    """Per client count: ms per strategy (stacked rows and list), the floors, the ratios;
    with ``baseline`` (another checkout's fedserver/strategy.py) its strategies too."""
    rng = np.random.default_rng(0)
    before = _load_strategy(baseline) if baseline is not None else None
    return {str(n): _aggregation_at(model, n, repeat, rng, before) for n in (10, 100)}


def _load_strategy(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location("baseline_strategy", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _aggregation_at(
    model: dict[str, np.ndarray],
    n: int,
    repeat: int,
    rng: np.random.Generator,
    before: Any,
) -> dict[str, Any]:
    updates = [
        (
            {k: v + rng.normal(0, 1e-3, v.shape).astype(np.float32) for k, v in model.items()},
            1.0 + i,
        )
        for i in range(n)
    ]
    # The server's round: rows filled upload by upload (fedserver.rounds), here in one go.
    stacked = stack(updates)
    flat32 = np.stack([np.concatenate([a[k].ravel() for k in model]) for a, _ in updates])
    shares = stacked.weights / stacked.weights.sum()
    shares32 = shares.astype(np.float32)
    runs: dict[str, list[float]] = {}

    def clock(label: str, fn: Any, times: int = 1) -> None:
        runs.setdefault(label, []).append(1e3 * _time(fn, times))

    for _ in range(repeat):  # interleaved, so that the floors see the same machine
        clock("floor_matvec_f32", lambda: shares32 @ flat32, 5)
        clock("floor_sort_f32", lambda: np.sort(flat32, axis=0))
        for name in STRATEGIES:
            clock(f"{name}_stacked", lambda name=name: aggregate(name, stacked), 3)
            clock(f"{name}_list", lambda name=name: aggregate(name, updates))
            if before is not None:
                clock(f"{name}_baseline", lambda name=name: before.aggregate(name, updates))

    def ratio(label: str, floor: str) -> float:
        return float(np.median(np.array(runs[label]) / np.array(runs[floor])))

    def best(label: str, floor: str) -> float:
        return float(min(runs[label]) / min(runs[floor]))

    pairs = {"fedavg_stacked_over_matvec": ("fedavg_stacked", "floor_matvec_f32"),
             "fedavg_list_over_matvec": ("fedavg_list", "floor_matvec_f32")}  # fmt: skip
    for name in ("median", "trimmed_mean"):
        pairs[f"{name}_stacked_over_sort"] = (f"{name}_stacked", "floor_sort_f32")
        pairs[f"{name}_list_over_sort"] = (f"{name}_list", "floor_sort_f32")
    ratios = {k: ratio(*v) for k, v in pairs.items()}
    # FedAvg sums with BLAS, not one client after another: how many float32 weights differ
    # from the sequential float64 sum the code before the issue computed.
    sequential = np.zeros(flat32.shape[1])
    for row, share in zip(flat32, shares, strict=True):
        sequential += row.astype(np.float64) * share
    ours = np.concatenate([v.ravel() for v in aggregate("fedavg", stacked).values()])
    differ = int(np.count_nonzero(ours != sequential.astype(np.float32)))
    return {
        "ms": {k: float(np.median(v)) for k, v in runs.items()},
        "ratios": ratios,
        "ratios_of_fastest": {k: best(*v) for k, v in pairs.items()},
        "fedavg_weights_differing_from_sequential_sum": differ,
        "repeat": repeat,
    }


def _bomb(name: str, elements: int) -> bytes:
    raw = safetensors.numpy.save({name: np.zeros(elements, np.float16)})
    return bytes(zstandard.ZstdCompressor(level=19).compress(raw))


def _zeros_bomb() -> bytes:
    return bytes(zstandard.ZstdCompressor(level=19).compress(b"\0" * (64 << 20)))


def hostile_set(model: dict[str, np.ndarray]) -> list[tuple[str, bytes, dict[str, str]]]:
    """(what, body, header overrides): every one must be refused."""
    good = {k: v + np.float32(1e-3) for k, v in model.items()}
    f16z = MEDIA_TYPES["f16z"]
    first, shape = next(iter(model)), next(iter(model.values())).shape
    wrong = {**good, first: np.zeros((shape[0] + 1, *shape[1:]), np.float32)}
    inflated = zstandard.ZstdDecompressor().decompress(encode_wire(good, "f16z"))
    longer = zstandard.ZstdCompressor(write_content_size=False).compressobj()
    trailing = longer.compress(inflated + b"\0" * (16 << 20)) + longer.flush()
    return [
        ("f16z: 574 B inflating to a 15.6 MB tensor", _bomb("w", 7_800_000), {"media": f16z}),
        ("f16z: a model tensor's name, 15.6 MB", _bomb(first, 7_800_000), {"media": f16z}),
        ("f16z: 64 MiB of zeros", _zeros_bomb(), {"media": f16z}),
        ("f16z: the model, then 16 MiB more (no declared size)", trailing, {"media": f16z}),
        ("f32: the model's size, one shape wrong", encode(wrong), {}),
        ("f32: NaN everywhere", encode({k: np.full_like(v, np.nan) for k, v in good.items()}), {}),
        ("f32: far from the base", encode({k: v + np.float32(100.0) for k, v in good.items()}), {}),
        ("f32: experience 1e308", encode(good), {"experience": "1e308"}),
        ("f32: experience inf", encode(good), {"experience": "inf"}),
        ("f32: a 16 MiB body", b"\0" * (16 << 20), {}),
    ]  # fmt: skip


def _post(url: str, body: bytes, client: str, key: str, over: dict[str, str]) -> str:
    headers = {
        "Content-Type": over.get("media", MEDIA_TYPES["f32"]),
        "X-Client-Id": client,
        "X-Base-Version": "0",
        "X-Round": "0",
        "X-Experience": over.get("experience", "1.0"),
        "Idempotency-Key": key,
        "X-Checksum-Sha256": checksum(body),
    }
    try:
        resp = httpx.post(f"{url}/v1/updates", content=body, headers=headers, timeout=60)
    except httpx.HTTPError as err:
        return type(err).__name__
    code = resp.json().get("error", "") if resp.status_code >= 400 else "ACCEPTED"
    return f"{resp.status_code} {code}"


def _hold_open(url: str, body: bytes, client: str, key: str) -> socket.socket:
    """An upload's headers and 10 of its body bytes, then nothing (a slow or dead link)."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=10)
    head = (
        f"POST /v1/updates HTTP/1.1\r\nHost: {host}\r\nContent-Type: {MEDIA_TYPES['f32']}\r\n"
        f"X-Client-Id: {client}\r\nX-Base-Version: 0\r\nX-Round: 0\r\nX-Experience: 1\r\n"
        f"Idempotency-Key: {key}\r\nX-Checksum-Sha256: {checksum(body)}\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    )
    sock.sendall(head.encode() + body[:10])
    return sock


def _memory_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1])
    raise KeyError(field)


def _burst(
    url: str,
    pid: int,
    model: dict[str, np.ndarray],
    cases: list[tuple[str, bytes, dict[str, str]]],
    identities: int,
    kind: str,
    size: int,
    idle: int,
) -> dict[str, Any]:
    """``size`` hostile uploads at once (and, ``mixed``, ``size // 8`` bodies held open) at
    the server ``pid`` listening on ``url``; its peak memory over ``idle`` KiB."""
    model_bytes = len(encode(model))
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # VmHWM := VmRSS
    start = _memory_kib(pid, "VmRSS")
    answers: list[str] = []
    held = [
        _hold_open(url, encode(model), f"uav{i % identities + 1}", f"held-{size}-{i}")
        for i in range(size // 8 if kind == "mixed" else 0)
    ]

    def send(i: int) -> None:
        _, body, over = cases[i % len(cases)]
        client_id = f"uav{(i + size // 8) % identities + 1}"
        answers.append(_post(url, body, client_id, f"h{size}-{i}", over))

    threads = [threading.Thread(target=send, args=(i,)) for i in range(size)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    elapsed = time.perf_counter() - t0
    time.sleep(max(0.0, 3.0 - elapsed))  # the held bodies stay open 3 s at least
    for sock in held:
        sock.close()
    time.sleep(0.5)
    peak = _memory_kib(pid, "VmHWM")
    return {
        "uploads": size,
        "held_open": len(held),
        "rss_before_mib": start / 1024,
        "peak_rss_mib": peak / 1024,
        "peak_over_idle_mib": (peak - idle) / 1024,
        "peak_over_idle_models": (peak - idle) * 1024 / model_bytes,
        "rss_after_mib": _memory_kib(pid, "VmRSS") / 1024,
        "answers": dict(Counter(answers).most_common()),
        "seconds": elapsed,
    }


def hostile(
    model: dict[str, np.ndarray], command: list[str] | None, identities: int, kind: str
) -> dict[str, Any]:
    """Peak server memory under bursts of hostile uploads from ``identities`` registered
    clients (the uploads take them in turn); nothing may be accepted. ``kind``: ``issue``
    (the issue's 574-byte f16z uploads only) or ``mixed`` (every case of ``hostile_set``,
    and bodies held open)."""
    cases = hostile_set(model)
    if kind == "issue":
        cases = cases[:1]
    model_bytes = len(encode(model))
    out: dict[str, Any] = {
        "set": kind,
        "model_f32_bytes": model_bytes,
        "identities": identities,
        "bursts": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        init = Path(tmp) / "init.safetensors"
        save_file(init, model)
        server = LocalServer(
            Path(tmp) / "state", init_model=init, clients=identities, command=command
        ).start()
        try:
            pid = server.pid
            with FedClient(server.url, "uav1") as client:
                before = client.status()
                client.fetch_model()  # the server as it is in use: one model served
            time.sleep(1.0)
            idle = _memory_kib(pid, "VmRSS")
            out["idle_rss_mib"] = idle / 1024
            for size in (40, 80):
                out["bursts"].append(
                    _burst(server.url, pid, model, cases, identities, kind, size, idle)
                )
            with FedClient(server.url, "uav1") as client:
                after = client.status()
        finally:
            server.stop()
    out["accepted"] = int(after["accepted"]) - int(before["accepted"])
    out["model_unchanged"] = after["checksum"] == before["checksum"]
    out["refused_by_reason"] = after.get("refused")
    out["cases"] = [what for what, _, _ in cases]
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
    p.add_argument("--repeat", type=int, default=5, help="aggregation repetitions")
    p.add_argument("--aggregation", action="store_true", help="only the aggregation timings")
    p.add_argument("--hostile", action="store_true", help="only the hostile-burst memory run")
    p.add_argument(
        "--identities",
        type=lambda v: [int(x) for x in v.split(",")],
        default=[1, 5, 80],
        help="--hostile: registered clients the uploads come from, one run each (default 1,5,80)",
    )
    p.add_argument(
        "--baseline-strategy",
        type=Path,
        help="--aggregation: also time this fedserver/strategy.py (another checkout's)",
    )
    p.add_argument(
        "--sets",
        type=lambda v: v.split(","),
        default=["issue", "mixed"],
        help="--hostile: issue (the 574-byte f16z uploads), mixed (every case), or both",
    )
    p.add_argument(
        "--server-command",
        help='the command that runs fedserver for --hostile (default: "python -m fedserver")',
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.aggregation or args.hostile:
        return _parts(args)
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
        "aggregation": aggregation(weights, args.repeat),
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
    _print_aggregation(report["aggregation"])
    for fmt, row in report["upload_rate"].items():
        print(
            f"uploads sustained ({args.clients} clients, {fmt}): {row['uploads_per_s']:.1f}/s "
            f"({row['accepted']} accepted in {row['seconds']:.1f} s)"
        )
    return 0


def _paper_sized(model_path: Path | None) -> tuple[dict[str, np.ndarray], str]:
    if model_path is not None:
        return load_checkpoint(model_path)[0], str(model_path)
    mission = load_mission("paper_gas_search", RULES)
    obs_dim = 16  # the paper's state
    weights = make_policy(mission, 1, obs_dim, seed=0).get_weights(0)
    return weights, "untrained, the paper's shapes (actor and critic 16-256-256-256)"


def _parts(args: argparse.Namespace) -> int:
    weights, origin = _paper_sized(args.model)
    report: dict[str, Any] = {
        "model": origin,
        "weights": int(sum(v.size for v in weights.values())),
    }
    if args.aggregation:
        report["aggregation"] = aggregation(weights, args.repeat, args.baseline_strategy)
    if args.hostile:
        command = shlex.split(args.server_command) if args.server_command else None
        report["hostile"] = [
            hostile(weights, command, n, kind) for kind in args.sets for n in args.identities
        ]
        report["server_command"] = args.server_command or "python -m fedserver"
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"model: {origin}, {report['weights']} weights")
    if args.aggregation:
        _print_aggregation(report["aggregation"])
    for h in report.get("hostile", []):
        print(
            f"hostile bursts, {h['set']} set ({report['server_command']}, "
            f"{h['identities']} identities): "
            f"idle RSS {h['idle_rss_mib']:.1f} MiB"
        )
        for b in h["bursts"]:
            print(
                f"  {b['uploads']} uploads + {b['held_open']} held open: peak "
                f"{b['peak_rss_mib']:.1f} MiB, {b['peak_over_idle_mib']:.1f} MiB over idle "
                f"({b['peak_over_idle_models']:.1f} models); {b['answers']}"
            )
        print(f"  accepted {h['accepted']}, model unchanged: {h['model_unchanged']}")
    return 0


def _print_aggregation(agg: dict[str, Any]) -> None:
    for n, row in agg.items():
        ms, r = row["ms"], row["ratios"]
        print(
            f"aggregation, {n:>3} clients (ms, stacked / list): "
            + ", ".join(f"{s} {ms[s + '_stacked']:.1f} / {ms[s + '_list']:.1f}" for s in STRATEGIES)
            + f"; floors: matvec {ms['floor_matvec_f32']:.1f}, sort {ms['floor_sort_f32']:.1f}"
        )
        print("  ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in r.items()))


if __name__ == "__main__":
    raise SystemExit(main())
