"""FRL rounds through a real federation server: the offline trainer's ``--federation http``.

``HttpFederation`` has the ``SimulatedChannel.run_round`` interface, but its rounds go
over HTTP on loopback: a ``fedserver serve`` process (``LocalServer``) with a bearer token
per UAV, and one ``FedClient`` per UAV that uploads its local model (to ``send_paths``
server ports at once: real duplicate sending), waits for the round to close, and fetches
the new global model. Nothing is lost on loopback, so the mission's loss probabilities
must be 0 here; the simulated channel is the tool for lossy links.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import yaml

from fedserver.channel import RoundResult
from fedserver.client import FedClient
from fedserver.codec import save_file
from fedserver.local import LocalServer
from fedserver.weights import NamedArrays
from missions import Mission

__all__ = ["HttpFederation"]

_ROUND_WAIT_S = 60.0


class HttpFederation:
    """A loopback federation server and one client per UAV (use as a context manager)."""

    def __init__(
        self, mission: Mission, initial: NamedArrays, work_dir: Path, n_clients: int
    ) -> None:
        fed = mission.federation
        if fed.upload_loss > 0 or fed.download_loss > 0:
            raise ValueError(
                "federation http runs over loopback, which loses nothing: set "
                "federation.upload_loss and federation.download_loss to 0, or use the "
                "simulated channel for lossy links"
            )
        self.n_clients = n_clients
        work_dir.mkdir(parents=True, exist_ok=True)
        mission_file = work_dir / "mission.yaml"
        mission_file.write_text(yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False))
        init_file = work_dir / "init.safetensors"
        save_file(init_file, initial)
        self.ids = [f"uav{i + 1}" for i in range(self.n_clients)]
        tokens = {cid: secrets.token_urlsafe(24) for cid in self.ids}
        tokens_file = work_dir / "tokens.yaml"
        tokens_file.write_text(yaml.safe_dump(tokens, sort_keys=False))
        self.server = LocalServer(
            work_dir / "state",
            mission=str(mission_file),
            init_model=init_file,
            tokens=tokens_file,
            ports=(0,) * fed.send_paths,
            # A long run publishes a model per round; nothing lags, so keep the last few.
            overrides=[]
            if fed.server.keep_models is not None
            else ["federation.server.keep_models=4"],
        )
        self._tokens = tokens
        self.clients: list[FedClient] = []
        self.versions = np.zeros(self.n_clients, dtype=np.int64)
        """The global version each UAV last received (its next upload's base)."""

    def __enter__(self) -> HttpFederation:
        self.server.start()
        self.clients = [FedClient(self.server.urls, cid, self._tokens[cid]) for cid in self.ids]
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for client in self.clients:
            client.close()
        self.server.stop()

    def run_round(
        self,
        round_id: int,
        local_models: Sequence[NamedArrays],
        weights: Sequence[float],
        global_model: NamedArrays,
        rng: np.random.Generator,
    ) -> RoundResult:
        """Upload the selected UAVs' models, wait for the round to close, fetch the result.

        ``round_id`` is the trainer's counter; the server numbers its own rounds. ``rng``
        and ``global_model`` are unused (the server selects and checks).
        """
        if not self.clients:
            raise RuntimeError("HttpFederation is used outside its with-block")
        n = self.n_clients
        sent0 = np.array([c.bytes_sent for c in self.clients], dtype=np.int64)
        got0 = np.array([c.bytes_received for c in self.clients], dtype=np.int64)
        status = self.clients[0].status()
        rnd = status["round"]
        selected = [self.ids.index(cid) for cid in rnd["selected"]]
        duplicates = 0
        for i in selected:
            receipt = self.clients[i].upload(
                local_models[i],
                base_version=int(self.versions[i]),
                experience=float(weights[i]),
                round_id=int(rnd["round_id"]),
            )
            duplicates += receipt.paths_ok - 1
        info = self._wait_closed(int(rnd["round_id"]))
        received = np.zeros(n, dtype=bool)
        new_global: NamedArrays | None = None
        if info["status"] == "aggregated":
            for i, client in enumerate(self.clients):
                model = client.fetch_model(version=int(info["new_version"]))
                if model is not None:
                    new_global = model.arrays
                    self.versions[i] = model.version
                    received[i] = True
        sent = np.array([c.bytes_sent for c in self.clients], dtype=np.int64) - sent0
        got = np.array([c.bytes_received for c in self.clients], dtype=np.int64) - got0
        for arr in (received, sent, got):
            arr.flags.writeable = False
        return RoundResult(
            round_id=round_id,
            selected=tuple(sorted(selected)),
            delivered=tuple(sorted(selected)),
            duplicates_removed=duplicates,
            new_global=new_global,
            received=received,
            bytes_up=sent,
            bytes_down=got,
        )

    def _wait_closed(self, server_round: int) -> dict[str, Any]:
        end = time.monotonic() + _ROUND_WAIT_S
        while True:
            info = self.clients[0].round(server_round)
            if info["status"] != "open":
                return info
            if time.monotonic() > end:
                raise TimeoutError(f"federation round {server_round} did not close")
            time.sleep(0.01)
