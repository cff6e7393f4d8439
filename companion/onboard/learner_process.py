"""PPO in a process of its own: the on-board learner's learning copy, optimiser and checkpoint.

Issue 11 item 6: a PPO update on a thread of the control loop's interpreter held its GIL
and stalled the setpoint stream for up to 0.22 s. Here the update runs in a child process
(``python -c`` calling :func:`run_child`, with this ``companion`` first on its path); the
control loop's interpreter only acts.

The child is a plain subprocess, not a multiprocessing 'spawn' child: spawn re-imports the
parent's ``__main__`` in the child (an unguarded script would start a learner from its
learner, and a guarded one still imports everything it imports). What crosses, and how:

- Arrays travel through one block of shared memory (a memfd: anonymous, gone when both
  processes have closed it, however they end) laid out by a :class:`Layout`: the
  network's parameters, and the rollout of one horizon. No array is ever serialised.
- A socket pair carries small JSON messages of scalars and strings, length-prefixed by
  ``multiprocessing.connection.Connection``'s ``send_bytes`` (no pickle): the child's
  start-up (``["init", mission JSON, layout, obs_dim, seed, checkpoint]``), then
  ``["update", n, last_value]``, ``["load"]`` and ``["stop"]`` to the child, and
  ``["updated", ms, diagnostics]`` or ``["error", traceback]`` back; ``diagnostics`` is
  :meth:`companion.core.ppo.Diagnostics.of_model`'s record, CleanRL's names (``losses/approx_kl``
  ...) and ``samples``.

Who may touch the shared block: at most one update is out at a time. While it is out, the
child owns the block (reads the rollout, writes the new parameters and the checkpoint, then
answers); otherwise the parent does. ``["load"]`` makes the child copy the block's
parameters into its learning copy (a global model); the parent writes parameters only
while no update is out, so the child's last load before an update always reads a whole set.

The child dies with its parent: it exits when the socket closes and, should another
process still hold the parent's end, when its parent pid changes. It ignores SIGINT so that
a Ctrl-C in the terminal leaves the parent's ``close`` to collect the last update.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch

from companion.core.actions import N_ACTIONS
from companion.core.policy import ActorCritic
from companion.core.ppo import PPO, PPOConfig, RolloutBuffer, compute_gae, per_model_batch
from companion.core.weights import save_checkpoint
from missions import Mission

__all__ = ["Layout", "LearnerFailed", "LearnerProcess"]

NICENESS = 10
"""The learner process's nice value: on a busy computer the control loop (and the rest of
the companion computer's work) gets a core first, and an update waits (see results.md)."""
PARENT_CHECK_S = 0.5
"""How often the child checks that its parent is still alive (s)."""
_ROLLOUT = (
    "obs",
    "actions",
    "logprobs",
    "values",
    "rewards",
    "dones",
    "valid",
    "truncation_values",
)
_PROJECT_ROOT = Path(__file__).resolve().parent.parent
"""Where this ``companion`` was imported from: the child imports the same code (first on
its path, ahead of the working directory that ``-c`` and ``-m`` would put there)."""
_CHILD = (
    "import sys; sys.path.insert(0, sys.argv[1]); "
    "from companion.onboard.learner_process import run_child; run_child(sys.argv[2:])"
)

Field = tuple[str, tuple[int, ...], str]


class LearnerFailed(RuntimeError):
    """The learner process raised, died or stopped answering; the message says which."""


@dataclass(frozen=True)
class Layout:
    """Where each array lives in the shared block: (name, shape, dtype) in order."""

    fields: tuple[Field, ...]

    @classmethod
    def for_learner(cls, policy: ActorCritic, horizon: int) -> Layout:
        """The parameters of ``policy`` (``param.0`` ... in ``parameters()`` order) and a
        rollout of ``horizon`` steps for one agent, as ``RolloutBuffer`` holds it."""
        params = tuple(
            (f"param.{i}", tuple(p.shape), "float32") for i, p in enumerate(policy.parameters())
        )
        buf = RolloutBuffer(horizon, 1, policy.obs_dim)
        rollout = tuple(
            (name, tuple(getattr(buf, name).shape), getattr(buf, name).dtype.str)
            for name in _ROLLOUT
        )
        return cls(params + rollout)

    @classmethod
    def from_json(cls, fields: Sequence[Sequence[Any]]) -> Layout:
        return cls(tuple((str(n), tuple(int(d) for d in s), str(t)) for n, s, t in fields))

    def _offsets(self) -> Iterator[tuple[str, tuple[int, ...], np.dtype[Any], int, int]]:
        offset = 0
        for name, shape, dtype in self.fields:
            dt = np.dtype(dtype)
            offset = -(-offset // 8) * 8  # every array starts 8-byte aligned
            size = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            yield name, shape, dt, offset, size
            offset += size

    @property
    def nbytes(self) -> int:
        return max((offset + size for *_, offset, size in self._offsets()), default=0)

    def views(self, block: Any) -> dict[str, np.ndarray]:
        """Numpy arrays over the shared block (no copy), by name."""
        raw = np.frombuffer(block, dtype=np.uint8)
        return {
            name: raw[offset : offset + size].view(dt).reshape(shape)
            for name, shape, dt, offset, size in self._offsets()
        }


def _param_pairs(policy: ActorCritic, views: dict[str, np.ndarray]) -> list[tuple[Any, Any]]:
    """(parameter, tensor over its shared copy), made once so that a copy allocates nothing."""
    pairs = []
    for i, p in enumerate(policy.parameters()):
        shared = torch.from_numpy(views[f"param.{i}"])
        if shared.shape != p.shape:
            raise ValueError(f"param.{i}: shared {tuple(shared.shape)}, model {tuple(p.shape)}")
        pairs.append((p, shared))
    return pairs


@torch.no_grad()
def _copy(pairs: list[tuple[Any, Any]], *, to_shared: bool) -> None:
    for param, shared in pairs:
        if to_shared:
            shared.copy_(param)
        else:
            param.copy_(shared)


def _anonymous_memory(nbytes: int) -> tuple[int, mmap.mmap]:
    """A file descriptor of shared memory nobody else can name, and its mapping."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("ppo-learner")
    else:  # no memfd (not Linux): an unlinked temporary file
        with tempfile.TemporaryFile() as fh:
            fd = os.dup(fh.fileno())
    os.ftruncate(fd, nbytes)
    return fd, mmap.mmap(fd, nbytes)


def _send(conn: Connection, message: list[Any]) -> None:
    conn.send_bytes(json.dumps(message).encode())


def _recv(conn: Connection) -> list[Any]:
    message = json.loads(conn.recv_bytes())
    if not isinstance(message, list) or not message:
        raise ValueError(f"not a learner message: {message!r}")
    return message


class LearnerProcess:
    """The parent's handle on one learner process (see the module docstring)."""

    def __init__(
        self,
        policy: ActorCritic,
        mission: Mission,
        *,
        checkpoint: Path | None = None,
        seed: int = 0,
    ) -> None:
        self.policy = policy
        """The parent's model, whose parameters go out and come back through the block."""
        self.layout = Layout.for_learner(policy, mission.learning.horizon)
        fd, self._block = _anonymous_memory(self.layout.nbytes)
        self.views = self.layout.views(self._block)
        self._pairs = _param_pairs(policy, self.views)
        self._rollout = [self.views[name] for name in _ROLLOUT]
        _copy(self._pairs, to_shared=True)  # the child starts from the parent's weights
        ours, theirs = socket.socketpair()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}  # one torch thread (project rule)
        try:
            self._popen = subprocess.Popen(
                [sys.executable, "-c", _CHILD, str(_PROJECT_ROOT),
                 str(theirs.fileno()), str(fd), str(self.layout.nbytes), str(os.getpid())],
                pass_fds=(theirs.fileno(), fd),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=env,
            )  # fmt: skip
        finally:
            theirs.close()  # the child's end lives in the child only: its death is an EOF
            os.close(fd)  # the mapping keeps the memory
        self._conn = Connection(ours.detach())
        self._send(
            [
                "init",
                mission.model_dump_json(),
                [list(f) for f in self.layout.fields],
                policy.obs_dim,
                seed,
                None if checkpoint is None else str(checkpoint),
            ]
        )

    @property
    def pid(self) -> int:
        return self._popen.pid

    def alive(self) -> bool:
        return self._popen.poll() is None

    def send_update(self, buffer: RolloutBuffer, last_value: float) -> None:
        """Copy the stored steps of ``buffer`` into the block and ask for an update."""
        n = buffer.pos
        for name, shared in zip(_ROLLOUT, self._rollout, strict=True):
            shared[:n] = getattr(buffer, name)[:n]
        self._send(["update", n, float(last_value)])

    def send_weights(self) -> None:
        """Copy the parent model's parameters into the block; the child loads them."""
        _copy(self._pairs, to_shared=True)
        self._send(["load"])

    def take_weights(self) -> None:
        """Copy the block's parameters (an update's result) into the parent model."""
        _copy(self._pairs, to_shared=False)

    def reply(self, timeout: float = 0.0) -> tuple[float, dict[str, float]] | None:
        """An update's answer, (ms, diagnostics by CleanRL's names), or None if none came
        within ``timeout``; :class:`LearnerFailed` if the child raised or is gone."""
        try:
            message = _recv(self._conn) if self._conn.poll(timeout) else None
        except (EOFError, OSError, ValueError):
            raise LearnerFailed(self._death()) from None
        if message is None:
            if not self.alive():
                raise LearnerFailed(self._death())
            return None
        if message[0] == "error":
            raise LearnerFailed(f"the learner process (pid {self.pid}) raised:\n{message[1]}")
        return float(message[1]), dict(message[2])

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the child to finish what it was sent and exit; kill it if it does not."""
        with contextlib.suppress(OSError):
            _send(self._conn, ["stop"])
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._popen.wait(timeout)
        self.kill()

    def kill(self) -> None:
        """End the child now (if still running) and release the socket."""
        if self.alive():
            self._popen.kill()
            self._popen.wait(5.0)
        self._conn.close()

    def _send(self, message: list[Any]) -> None:
        try:
            _send(self._conn, message)
        except OSError:
            raise LearnerFailed(self._death()) from None

    def _death(self) -> str:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._popen.wait(0.2)  # its socket is closed: it is dead or all but
        code = self._popen.returncode
        how = "is still running" if code is None else f"exited with code {code}"
        if code is not None and code < 0:
            how = f"was killed by {signal.Signals(-code).name}"
        return f"the learner process (pid {self.pid}) {how} and no longer answers"


# -- the child --------------------------------------------------------------------------


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_CHECK_S)
    os._exit(0)  # orphaned: nobody is left to use what we would learn


def serve(conn: Connection, block: Any) -> None:
    """The learner's main loop: answer init, update, load and stop messages in order."""
    torch.set_num_threads(1)
    _, mission_json, fields, obs_dim, seed, checkpoint = _recv(conn)
    mission = Mission.model_validate_json(mission_json)
    lc = mission.learning
    learn = ActorCritic(1, obs_dim, N_ACTIONS, lc.actor_hidden, lc.critic_hidden, seed)
    cfg = PPOConfig.from_learning(lc)
    ppo = PPO(learn, cfg, seed=seed)
    views = Layout.from_json(fields).views(block)
    pairs = _param_pairs(learn, views)
    _copy(pairs, to_shared=False)
    path = None if checkpoint is None else Path(checkpoint)
    while True:
        try:
            message = _recv(conn)
        except EOFError:
            return  # the parent is gone
        if message[0] == "stop":
            return
        if message[0] == "load":
            _copy(pairs, to_shared=False)
        elif message[0] == "update":
            _, n, last_value = message
            t0 = time.perf_counter()
            obs, actions, logprobs, values, rewards, dones, valid, cut = (
                views[name][:n] for name in _ROLLOUT
            )
            adv, ret = compute_gae(
                rewards, values, dones, np.array([last_value]), cfg.gamma, cfg.gae_lambda, cut
            )
            diagnostics = ppo.update(
                per_model_batch(obs, actions, logprobs, values, adv, ret, valid)
            )
            ms = 1e3 * (time.perf_counter() - t0)
            _copy(pairs, to_shared=True)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                save_checkpoint(path, learn.get_weights(0), mission, obs_dim)
            _send(conn, ["updated", ms, diagnostics.of_model(0)])
        else:
            raise ValueError(f"unknown learner message {message[0]!r}")


def main(argv: Sequence[str]) -> int:
    """The learner process, given SOCKET_FD MEMORY_FD NBYTES PARENT_PID; its exit code."""
    sock_fd, mem_fd, nbytes, parent_pid = (int(a) for a in argv)
    # Before any thread starts (on Linux a thread inherits these; torch's too): an update is
    # never urgent, a setpoint always is. SCHED_BATCH also stops a waking learner from
    # preempting whatever runs.
    os.nice(NICENESS)
    if hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    conn = Connection(sock_fd)
    block = mmap.mmap(mem_fd, nbytes)
    os.close(mem_fd)
    try:
        serve(conn, block)
    except Exception:
        with contextlib.suppress(OSError):
            _send(conn, ["error", traceback.format_exc()])
        return 1
    return 0


def run_child(argv: Sequence[str]) -> NoReturn:
    """The learner process's entry point: :func:`main`, then exit at once."""
    code = main(argv)
    sys.stderr.flush()
    # Everything is written (the checkpoint atomically, before the answer): skip the
    # interpreter's teardown of torch, 0.45 s of CPU beside the control loop here.
    os._exit(code)
