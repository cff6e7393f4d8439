"""``companion swarm``: the whole system as one run, over real processes and sockets.

A real ``fedserver serve``, a real ``sim-vehicle`` and one real ``companion fly --control
stdio`` per UAV, started by the real command; the ground-station page read in Debian's
Chromium while it runs; faults made with ``kill -9``.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/companion/pagehelpers.py
import pagehelpers

from companion.offline.train import CSV_FIELDS as TRAIN_FIELDS

ROOT = Path(__file__).resolve().parents[2]


def swarm(out: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "swarm", "--mission", "quick", "-n", "2",
         "--speedup", "10", "--out", str(out), "--no-progress", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


class Stderr:
    """The run's stderr, read on a thread (the page's URL comes on it)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        assert proc.stderr is not None
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, stream: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            self.lines.append(line.rstrip())

    def page_url(self, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines:
                if line.startswith("ground station: "):
                    return line.split(": ", 1)[1]
            time.sleep(0.05)
        raise AssertionError("no page URL:\n" + "\n".join(self.lines))


def rows(out: Path) -> list[dict[str, str]]:
    path = out / "episodes.csv"
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def wait_rows(out: Path, n: int, proc: subprocess.Popen[str], timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while len(rows(out)) < n:
        assert proc.poll() is None, f"the run ended early ({proc.returncode})"
        assert time.monotonic() < deadline, f"fewer than {n} rows in {timeout:g} s"
        time.sleep(0.1)


def pids_with(*words: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = [a.decode(errors="replace") for a in argv]
        if all(any(w in a for a in text) for w in words):
            found.append(int(entry.name))
    return found


def acked_by_client(out: Path) -> Counter[str]:
    """Uploads the server acknowledged to each companion, over all its process lives (the
    last report of each life: ``--- start`` separates them in its log)."""
    acked: Counter[str] = Counter()
    for log in sorted((out / "logs").glob("uav*.log")):
        for life in log.read_text().split("--- start ")[1:]:
            last = 0
            for line in life.splitlines():
                if line.startswith('{"event": "episode_done"'):
                    last = int(json.loads(line)["uploads_acked"])
            acked[log.stem] += last
    return acked


def ledger_uploads(out: Path) -> Counter[str]:
    db = sqlite3.connect(out / "fed" / "ledger.sqlite")
    try:
        return Counter(dict(db.execute("SELECT client, COUNT(*) FROM uploads GROUP BY client")))
    finally:
        db.close()


def check_results(out: Path, episodes: int, n: int = 2) -> list[dict[str, str]]:
    table = rows(out)
    assert len(table) == episodes * n
    assert set(TRAIN_FIELDS) <= set(table[0])  # companion train's columns
    pairs = Counter((int(r["episode"]), int(r["agent"])) for r in table)
    assert pairs == Counter({(e, a): 1 for e in range(episodes) for a in range(n)})
    truth = [json.loads(line) for line in (out / "truth.jsonl").read_text().splitlines()]
    assert len(truth) >= episodes + 1  # the start, then one map per reset
    for r in table:
        assert int(r["env_steps"]) >= 1 or r["restarted"] == "1"  # killed before a decision
        assert r["source_east"] != ""
    return table


@pytest.mark.skipif(pagehelpers.skip_reason() is not None, reason=str(pagehelpers.skip_reason()))
def test_a_live_swarm_flies_learns_federates_and_shows_itself(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = swarm(out, "--episodes", "3")
    err = Stderr(proc)
    try:
        url = err.page_url()
        with pagehelpers.open_page(url) as (page, console):
            pagehelpers.wait_updates(page, 1, timeout_s=30.0)
            deadline = time.monotonic() + 60.0
            while len(pagehelpers.uav_positions(page)) < 2 and time.monotonic() < deadline:
                time.sleep(0.2)
            first = pagehelpers.uav_positions(page)
            first_round = pagehelpers.round_id(page)
            moved = False
            advanced = False
            while time.monotonic() < deadline and not (moved and advanced):
                time.sleep(0.5)
                now = pagehelpers.uav_positions(page)
                moved = moved or any(now.get(i) != first.get(i) for i in first)
                rnd = pagehelpers.round_id(page)
                advanced = advanced or (
                    rnd is not None and (first_round is None or rnd > first_round)
                )
            problems = list(console)
        assert len(first) == 2
        assert moved, "no UAV position changed on the page"
        assert advanced, f"the round counter stayed at {first_round}"
        assert problems == []
        assert proc.wait(240) == 0, "\n".join(err.lines[-30:])
    finally:
        if proc.poll() is None:
            proc.kill()
    check_results(out, 3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes_done"] == 3 and not summary["interrupted"]
    assert summary["server"]["accepted"] >= 2 and summary["server"]["version"] >= 1
    assert summary["companion_restarts"] == 0 and summary["server_restarts"] == 0
    assert (out / "map.png").stat().st_size > 10_000
    assert (out / "scores.png").stat().st_size > 5_000
    # Every companion flew from the server's model and federated: nothing was refused.
    assert summary["server"]["rejected"] == 0
    assert sum(ledger_uploads(out).values()) == summary["server"]["accepted"]


def events(log: Path, kind: str) -> list[dict[str, object]]:
    return [
        json.loads(line)
        for line in log.read_text().splitlines()
        if line.startswith("{") and f'"event": "{kind}"' in line
    ]


KILL_RUN = ("--episodes", "3", "--no-page", "--set", "federation.server.round_deadline_s=5")
"""The fault run: a round whose companion died closes at a 5 s deadline (quorum 1), not the
mission's 30 s: the live companions wait for each round's model."""


@pytest.mark.slow  # 50-68 s; the default run flies, learns and federates a live swarm
def test_kill_9_of_a_companion_and_the_server_then_ctrl_c_then_resume(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = swarm(out, *KILL_RUN)
    err = Stderr(proc)
    try:
        wait_rows(out, 2, proc)  # episode 0 is in
        (companion,) = pids_with("companion.cli", "--client-id", "uav1", str(out))
        os.kill(companion, signal.SIGKILL)
        (server,) = pids_with("fedserver", "serve", str(out / "fed"))
        os.kill(server, signal.SIGKILL)
        wait_rows(out, 4, proc)  # episode 1 flew through both restarts
        deadline = time.monotonic() + 60.0
        while len(events(out / "logs" / "uav2.log", "in_control")) < 3:  # episode 2 flies
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(120) == 130, "\n".join(err.lines[-30:])
    finally:
        if proc.poll() is None:
            proc.kill()
    assert pids_with(str(out)) == []  # every process of the run has ended
    for log in (out / "logs").glob("uav*.log"):  # and each landed its vehicle first
        assert events(log, "end_action")[-1]["action"] == "land", log.name
        assert len(events(log, "landed")) == 1, log.name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["episodes_done"] == 2
    table = check_results(out, 2)  # the interrupted episode is not in
    assert summary["companion_restarts"] >= 1 and summary["server_restarts"] >= 1
    # Killed mid-episode, its row of that episode is flagged; killed between episodes, it
    # is restarted before the next: either way only uav1's rows can be.
    assert {r["agent"] for r in table if r["restarted"] == "1"} <= {"0"}
    assert (out / "logs" / "uav1.log").read_text().count("--- start ") >= 2
    # Every upload the server acknowledged to a companion is in its ledger.
    acked, ledger = acked_by_client(out), ledger_uploads(out)
    assert acked["uav1"] >= 1 and acked["uav2"] >= 1
    for client, count in acked.items():
        assert ledger[client] >= count, (client, ledger, acked)
    # The same command again resumes after the last whole episode and ends the run.
    proc = swarm(out, *KILL_RUN)
    assert proc.wait(240) == 0, proc.stderr.read() if proc.stderr else ""
    check_results(out, 3)
