"""``fedserver``: the federation service on the ground station (or a header UAV).

    fedserver serve --mission M --state-dir DIR [--host H] [--port P ...] [--tokens FILE]
                    [--tls-cert C --tls-key K] [--init-model FILE] [--clients N] [--set F=V]
    fedserver tokens --clients N --out FILE

Bad input (a broken mission or tokens file, a state folder without a model) is one line,
``fedserver: error: ...``, and exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import yaml

from fedserver.codec import MalformedWeights, decode
from fedserver.store import Store
from fedserver.weights import NamedArrays
from missions import MissionError, load_mission, parse_overrides

__all__ = ["load_tokens", "main"]

log = logging.getLogger("fedserver")

_MIN_TOKEN = 16


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (MissionError, ValueError, OSError) as exc:
        print(f"fedserver: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedserver", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(required=True, metavar="COMMAND")
    s = sub.add_parser("serve", help="run the federation service")
    s.add_argument("--mission", default="paper_gas_search", help="mission file or bundled name")
    s.add_argument("--state-dir", type=Path, required=True, help="ledger and model files")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument(
        "--port",
        type=int,
        action="append",
        default=None,
        help="port to listen on (repeat for several paths; 0 picks a free one; default 8080)",
    )
    s.add_argument("--tokens", type=Path, help="YAML file: client id -> bearer token")
    s.add_argument("--tls-cert", type=Path)
    s.add_argument("--tls-key", type=Path)
    s.add_argument("--init-model", type=Path, help="safetensors model to start from (version 0)")
    s.add_argument(
        "--clients",
        type=int,
        default=None,
        help="without --tokens: register uav1..uavN (default: the mission's swarm size)",
    )
    s.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    s.add_argument("--ready-file", type=Path, help="write the listening URLs here as JSON")
    s.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    s.set_defaults(func=_cmd_serve)

    t = sub.add_parser("tokens", help="write a tokens file with a fresh token per client")
    t.add_argument("--clients", type=int, required=True)
    t.add_argument("--out", type=Path, required=True)
    t.set_defaults(func=_cmd_tokens)
    return p


def load_tokens(path: Path) -> dict[str, str]:
    """client id -> token from a YAML mapping; errors name the file and the entry."""
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not YAML: {err}") from None
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: expected a mapping of client id to token")
    out: dict[str, str] = {}
    for client, token in data.items():
        if not isinstance(client, str) or not client or len(client) > 64:
            raise ValueError(f"{path}: client id {client!r} must be a string of 1 to 64 chars")
        if not isinstance(token, str) or len(token) < _MIN_TOKEN:
            raise ValueError(f"{path}: {client}: token must be a string of {_MIN_TOKEN}+ chars")
        out[client] = token
    if len(set(out.values())) != len(out):
        raise ValueError(f"{path}: two clients share a token")
    return out


def _cmd_tokens(args: argparse.Namespace) -> int:
    if args.clients < 1:
        raise ValueError(f"--clients must be at least 1, got {args.clients}")
    tokens = {f"uav{i + 1}": secrets.token_urlsafe(24) for i in range(args.clients)}
    args.out.write_text(yaml.safe_dump(tokens, sort_keys=False))
    os.chmod(args.out, 0o600)
    print(f"wrote {len(tokens)} tokens to {args.out}")
    return 0


def _read_model(path: Path) -> tuple[NamedArrays, dict[str, str]]:
    data = path.read_bytes()
    try:
        arrays = decode(data)
    except MalformedWeights as err:
        raise ValueError(f"{path}: {err}") from None
    header_len = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8 : 8 + header_len]).get("__metadata__") or {}
    return arrays, {str(k): str(v) for k, v in meta.items() if k != "version"}


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from fedserver.app import create_app
    from fedserver.rounds import Coordinator

    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    mission = load_mission(args.mission, parse_overrides(args.set))
    tokens = load_tokens(args.tokens) if args.tokens else None
    if tokens is not None:
        clients = list(tokens)
    else:
        n = args.clients if args.clients is not None else mission.swarm.n_uavs
        if n < 1:
            raise ValueError(f"--clients must be at least 1, got {n}")
        clients = [f"uav{i + 1}" for i in range(n)]
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    initial, meta = _read_model(args.init_model) if args.init_model else (None, None)
    store = Store(args.state_dir)
    coordinator = Coordinator(
        mission.federation, clients, store, now=time.time(), initial_model=initial, metadata=meta
    )
    app = create_app(coordinator, tokens=tokens)
    ports = args.port or [8080]
    sockets = []
    for port in ports:
        sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((args.host, port))
        except OSError as err:
            raise OSError(f"cannot listen on {args.host}:{port}: {err.strerror}") from None
        sock.listen(128)
        sockets.append(sock)
    scheme = "https" if args.tls_cert else "http"
    urls = [f"{scheme}://{args.host}:{s.getsockname()[1]}" for s in sockets]
    config = uvicorn.Config(
        app,
        log_level=args.log_level,
        ssl_certfile=str(args.tls_cert) if args.tls_cert else None,
        ssl_keyfile=str(args.tls_key) if args.tls_key else None,
        timeout_graceful_shutdown=2,
    )
    server = uvicorn.Server(config)
    fed = mission.federation
    print(
        f"fedserver: {fed.server.mode} rounds, {fed.strategy}, {len(clients)} clients, "
        f"version {coordinator.version}, state in {args.state_dir}",
        flush=True,
    )
    for url in urls:
        print(f"fedserver: listening on {url}", flush=True)
    if args.ready_file is not None:
        tmp = args.ready_file.with_name(f".{args.ready_file.name}.tmp")
        tmp.write_text(json.dumps({"urls": urls, "pid": os.getpid()}))
        os.replace(tmp, args.ready_file)
    server.run(sockets=sockets)
    store.close()
    return 0
