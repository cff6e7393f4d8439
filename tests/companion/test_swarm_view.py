"""The swarm run's terminal view (``companion.swarm.view``), fed as ``SwarmRun.run`` feeds it.

A real ``SwarmRun`` (nothing started: no server, simulator or companions) whose
``SwarmState`` takes what the processes would say: the companions' JSON lines, the
simulator's ground truth, the server's status; after each episode the view is told
``episode_done``. The view writes to ``sys.stderr``, swapped here for a ``StringIO``; one
that says it is a terminal (``isatty``, what the view asks) gets the redrawn lines, which a
small terminal model (carriage return, newline, cursor up) turns into the rows a person
would see.
"""

from __future__ import annotations

import io
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from companion.swarm.run import SwarmOptions, SwarmRun
from companion.swarm.status import ServerStatus, SwarmStatus
from companion.swarm.view import TerminalView, server_line, uav_line

SOURCE = [20.0, 10.0, 10.0]
TRUTH = {
    "episode": 0,
    "map": 0,
    "sources": [SOURCE],
    "strengths": [1.0],
    "towers": {"centres": [[-20.0, -20.0]], "radius": 1.0},
}
"""One line of the simulator's ``truth.jsonl`` (the fields the status reads)."""
URL = "http://127.0.0.1:8765"
WAIT_S = 5.0
CURSOR_UP = "\x1b[A"


# -- what the processes say ------------------------------------------------------------


def decision(pos: list[float], score: float, mode: str = "OFFBOARD") -> dict[str, Any]:
    """A companion's ``decision`` line (``companion.onboard.agent``)."""
    return {
        "wall_s": 1.0,
        "event": "decision",
        "t": 1.0,
        "pos": pos,
        "action": 0,
        "gas": 0.01,
        "score": score,
        "mode": mode,
    }


def episode_done(episode: int, score: float) -> dict[str, Any]:
    """A companion's ``episode_done`` line (``companion.onboard.episodes``)."""
    return {
        "event": "episode_done",
        "episode": episode,
        "score": score,
        "reached": False,
        "end_reason": "time_limit",
        "final_position_enu": [0.0, 0.0, 10.0],
    }


COLLISION = {"event": "intervention", "reason": "collision", "detail": "ranging clearance"}
ARRIVED = {"event": "arrived", "position": [17.0, 6.0, 10.0]}


def server(
    *,
    round_id: int | None,
    version: int,
    accepted: int = 0,
    duplicates: int = 0,
    rejected: int = 0,
    restarts: int = 0,
    mode: str = "sync",
) -> ServerStatus:
    """What ``SwarmState.poll_server`` makes of the server's ``GET /v1/status``."""
    return ServerStatus(
        url=URL,
        up=True,
        mode=mode,
        version=version,
        round_id=round_id,
        round_status=None if round_id is None else "open",
        accepted=accepted,
        duplicates=duplicates,
        rejected=rejected,
        restarts=restarts,
    )


def new_run(
    out: Path, *, n: int = 3, learn: bool = True, vehicles: tuple[str, ...] = ()
) -> SwarmRun:
    return SwarmRun(
        SwarmOptions(
            out=out,
            mission="quick",
            n=n,
            episodes=3,
            learn=learn,
            page=False,
            vehicles=list(vehicles),
        )
    )


# -- reading what the view wrote -------------------------------------------------------


def screen(raw: str) -> list[str]:
    """The rows a terminal shows after ``raw``: ``\\r`` goes to column 0, ``\\n`` to the
    next row's start (a terminal's output turns it into CR LF), ``ESC [ A`` a row up; text
    overwrites what is there. Trailing blank rows are dropped."""
    rows: list[list[str]] = [[]]
    row = col = 0
    for token in re.findall(r"\x1b\[[0-9;]*[A-Za-z]|.", raw, flags=re.DOTALL):
        if token == CURSOR_UP:
            row = max(row - 1, 0)
        elif token.startswith("\x1b"):
            raise AssertionError(f"an escape sequence the terminal model lacks: {token!r}")
        elif token == "\r":
            col = 0
        elif token == "\n":
            row, col = row + 1, 0
        else:
            rows.extend([] for _ in range(row + 1 - len(rows)))
            line = rows[row]
            line.extend(" " * (col + 1 - len(line)))
            line[col] = token
            col += 1
    text = ["".join(line).rstrip() for line in rows]
    while text and not text[-1]:
        text.pop()
    return text


class Terminal(io.StringIO):
    """A stream that says it is a terminal, and keeps the screen after every write."""

    def __init__(self) -> None:
        super().__init__()
        self.screens: list[list[str]] = []

    def isatty(self) -> bool:
        return True

    def write(self, s: str) -> int:
        n = super().write(s)
        self.screens.append(screen(self.getvalue()))
        return n


@dataclass(frozen=True)
class UavRow:
    """The fields of one UAV's line."""

    id: int
    state: str
    mode: str
    distance: str
    score: str
    restarts: int = 0

    PATTERN = re.compile(
        r"uav(?P<id>\d+)\s+(?P<state>[a-z]+)\s+(?P<mode>\S+)\s+to source\s+"
        r"(?P<distance>-|\d+\.\d m)\s+score\s+(?P<score>-|-?\d+\.\d\d)"
        r"(?:\s+restarts (?P<restarts>\d+))?"
    )

    @classmethod
    def parse(cls, text: str) -> UavRow | None:
        """The fields, or None when ``text`` is not exactly one UAV line."""
        m = cls.PATTERN.fullmatch(text)
        if m is None:
            return None
        return cls(
            int(m["id"]), m["state"], m["mode"], m["distance"], m["score"], int(m["restarts"] or 0)
        )


SERVER_UP = re.compile(
    r"server\s+round (?P<round>\S+) (?P<round_status>\S*)\s+version (?P<version>\S+)\s+"
    r"accepted (?P<accepted>\d+)\s+duplicates (?P<duplicates>\d+)\s+rejected (?P<rejected>\d+)"
    r"(?:\s+restarts (?P<restarts>\d+))?"
)
SERVER_DOWN = re.compile(r"server\s+DOWN \(restarts (?P<restarts>\d+)\)")
SERVER_NONE = re.compile(r"server\s+\(none: not learning\)")
BAR = re.compile(r"episodes:\s+\d+%\|[^|]*\|\s*(?P<done>\d+)/(?P<total>\d+) [^\r\n]*")
EPISODE_LINE = re.compile(
    r"episode (?P<done>\d+)/(?P<total>\d+): mean score (?P<mean>\S+); (?P<uavs>uav.*?); "
    r"(?P<server>server.*)"
)


def server_fields(text: str) -> dict[str, str | None] | None:
    """A live server's line as its fields, or None when ``text`` is not exactly one."""
    m = SERVER_UP.fullmatch(text)
    return None if m is None else m.groupdict()


def up_fields(
    round_id: int,
    version: int,
    accepted: int,
    duplicates: int,
    rejected: int,
    restarts: int | None = None,
) -> dict[str, str | None]:
    return {
        "round": str(round_id),
        "round_status": "open",
        "version": str(version),
        "accepted": str(accepted),
        "duplicates": str(duplicates),
        "rejected": str(rejected),
        "restarts": None if restarts is None else str(restarts),
    }


def wait_for(what: str, done: Any) -> None:
    end = time.monotonic() + WAIT_S
    while not done():
        assert time.monotonic() < end, f"{what}: not within {WAIT_S} s"
        time.sleep(0.01)


# -- a run in a log --------------------------------------------------------------------


@dataclass(frozen=True)
class Flown:
    run: SwarmRun
    raw: str
    """Everything the view wrote."""
    statuses: list[SwarmStatus]
    """The run's status as each episode ended, after ``finish_episode`` (in the log)."""
    mid: list[str]
    """The terminal's rows after the first redraw (empty in a log)."""
    screens: list[list[str]]
    """The terminal's rows after each write (empty in a log)."""


@pytest.fixture(scope="module")
def in_a_log(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """Three episodes of three UAVs with ``sys.stderr`` a file-like log (no terminal).

    1: UAV 1 arrives, 2 crashes, 3 is still searching at the time-out; round 1 open.
    2: 1 holds, 2's companion dies (restarting), 3 lands; round 2 with a duplicate and a
    rejected upload. 3: all land, and the server is down.
    """
    run = new_run(tmp_path_factory.mktemp("log"))
    state = run.state
    log = io.StringIO()
    statuses = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "stderr", log)
        with TerminalView(run, enabled=True) as view:
            state.new_episode(0, TRUTH)
            state.server = server(round_id=1, version=0, accepted=2)
            for line in (decision([17.0, 6.0, 10.0], 12.5), ARRIVED, episode_done(0, 12.5)):
                state.take_line(0, line)
            for line in (decision([0.0, 0.0, 10.0], -3.25), COLLISION, episode_done(0, -3.25)):
                state.take_line(1, line)
            state.take_line(2, decision([8.0, 10.0, 10.0], 0.5))
            state.time_out()
            state.finish_episode()
            statuses.append(run.status())
            view.episode_done(1)

            state.new_episode(1, TRUTH)
            state.server = server(round_id=2, version=1, accepted=5, duplicates=1, rejected=1)
            hold = {"event": "end_action", "action": "hold"}
            for line in (decision([18.0, 9.0, 10.0], 4.0), episode_done(1, 4.0), hold):
                state.take_line(0, line)
            state.take_line(1, decision([1.0, 1.0, 10.0], 1.0))
            state.died(1, 1)
            for line in (decision([9.0, 9.0, 10.0], 7.0), episode_done(1, 7.0)):
                state.take_line(2, line)
            state.take_line(2, {"event": "landed"})
            state.finish_episode()
            statuses.append(run.status())
            view.episode_done(2)

            state.new_episode(2, TRUTH)
            state.server_down(URL, 1)
            for i, score in enumerate((2.0, 2.5, 3.5)):
                land = {"event": "end_action", "action": "land"}
                for line in (decision([5.0, 5.0, 10.0], score), episode_done(2, score), land):
                    state.take_line(i, line)
            state.finish_episode()
            statuses.append(run.status())
            view.episode_done(3)
    return Flown(run, log.getvalue(), statuses, [], [])


def test_log_has_one_line_per_episode_with_its_mean_score_and_the_server(in_a_log: Flown) -> None:
    lines = [m for line in in_a_log.raw.splitlines() if (m := EPISODE_LINE.search(line))]

    assert [(m["done"], m["total"], m["mean"]) for m in lines] == [
        ("1", "3", "3.25"),  # (12.5 - 3.25 + 0.5) / 3
        ("2", "3", "4.00"),  # (4 + 1 + 7) / 3: the dead companion's row keeps its score
        ("3", "3", "2.67"),
    ]
    assert server_fields(lines[0]["server"]) == up_fields(1, 0, 2, 0, 0)
    assert server_fields(lines[1]["server"]) == up_fields(2, 1, 5, 1, 1)
    down = SERVER_DOWN.fullmatch(lines[2]["server"])
    assert down is not None and down["restarts"] == "1", lines[2]["server"]


def test_log_has_no_progress_bar_redraws(in_a_log: Flown) -> None:
    raw = in_a_log.raw

    assert "\r" not in raw
    assert not [line for line in raw.splitlines() if BAR.search(line)]
    assert len([line for line in raw.splitlines() if line.startswith("episode ")]) == 3


def test_log_line_names_each_uav_state_and_score(in_a_log: Flown) -> None:
    lines = [m.group(0) for line in in_a_log.raw.splitlines() if (m := EPISODE_LINE.search(line))]
    expected = [
        [(1, "arrived", "12.50"), (2, "crashed", "-3.25"), (3, "searching", "0.50")],
        [(1, "holding", "4.00"), (2, "restarting", "1.00"), (3, "landed", "7.00")],
        [(1, "landed", "2.00"), (2, "landed", "2.50"), (3, "landed", "3.50")],
    ]
    # The status the run had at each episode's end says the same (the inputs are right).
    assert [[(u.id, u.state, f"{u.score:.2f}") for u in s.uavs] for s in in_a_log.statuses] == (
        expected
    )

    assert len(lines) == 3
    for line, uavs in zip(lines, expected, strict=True):
        parts = {int(m[1]): m[0] for m in re.finditer(r"\buav(\d+)\b.*?(?=\buav\d|$)", line)}
        for uav_id, state, score in uavs:
            assert uav_id in parts, line
            assert state in parts[uav_id] and score in parts[uav_id], line


# -- a run on a terminal ---------------------------------------------------------------


@pytest.fixture(scope="module")
def on_a_terminal(tmp_path_factory: pytest.TempPathFactory) -> Flown:
    """Two of three episodes of three UAVs with ``sys.stderr`` a terminal.

    1: UAVs 1 and 2 searching, 3 not heard from; round 1. Once the view has redrawn that
    (its thread does, twice a second) the episode ends. 2: UAV 1 arrives, 2 crashes, 3's
    companion dies; round 2 with a duplicate and a rejected upload. Then the run ends.
    """
    run = new_run(tmp_path_factory.mktemp("tty"))
    state = run.state
    term = Terminal()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "stderr", term)
        with TerminalView(run, enabled=True) as view:
            state.new_episode(0, TRUTH)
            state.server = server(round_id=1, version=0)
            state.take_line(0, decision([2.0, 10.0, 10.0], 1.0))
            state.take_line(1, decision([0.0, 0.0, 10.0], 0.5))
            wait_for("the first redraw", lambda: re.search(r"server\s+round 1", term.getvalue()))
            mid = screen(term.getvalue())
            state.take_line(0, episode_done(0, 1.0))
            state.take_line(1, episode_done(0, 0.5))
            state.time_out()
            state.finish_episode()
            view.episode_done(1)

            state.new_episode(1, TRUTH)
            state.server = server(round_id=2, version=1, accepted=5, duplicates=1, rejected=1)
            for line in (decision([17.0, 6.0, 10.0], 12.5), ARRIVED, episode_done(1, 12.5)):
                state.take_line(0, line)
            for line in (decision([0.0, 0.0, 10.0], -3.25), COLLISION, episode_done(1, -3.25)):
                state.take_line(1, line)
            state.died(2, 1)
            state.finish_episode()
            view.episode_done(2)
    return Flown(run, term.getvalue(), [], mid, term.screens)


MID_UAVS = [
    UavRow(1, "searching", "OFFBOARD", "18.0 m", "1.00"),
    UavRow(2, "searching", "OFFBOARD", "22.4 m", "0.50"),
    UavRow(3, "starting", "-", "-", "-"),
]
END_UAVS = [
    UavRow(1, "arrived", "OFFBOARD", "5.0 m", "12.50"),
    UavRow(2, "crashed", "OFFBOARD", "22.4 m", "-3.25"),
    UavRow(3, "restarting", "-", "-", "-", restarts=1),
]


def test_terminal_shows_the_bar_then_one_row_per_uav_then_the_server(
    on_a_terminal: Flown,
) -> None:
    rows = on_a_terminal.mid

    assert len(rows) == 5, rows  # the bar, 3 UAVs, the server: nothing appended
    assert (m := BAR.fullmatch(rows[0])) and (m["done"], m["total"]) == ("0", "3"), rows
    assert [UavRow.parse(r) for r in rows[1:4]] == MID_UAVS
    assert server_fields(rows[4]) == up_fields(1, 0, 0, 0, 0)


def test_terminal_rewrites_the_uav_rows_in_place_as_their_states_change(
    on_a_terminal: Flown,
) -> None:
    # The screen, write by write: once the view redrew the second episode's end, the same
    # five rows hold the new states, and the old ones are gone from the screen.
    later = [
        rows
        for rows in on_a_terminal.screens
        if len(rows) == 5
        and [UavRow.parse(r) for r in rows[1:4]] == END_UAVS
        and server_fields(rows[4]) == up_fields(2, 1, 5, 1, 1)
    ]

    assert "searching" in on_a_terminal.raw  # it was drawn, and then drawn over
    assert later, on_a_terminal.screens[-1]
    rows = later[0]
    assert BAR.fullmatch(rows[0]), rows
    assert not [r for r in rows if re.search(r"\b(searching|starting|round 1)\b", r)], rows


def test_terminal_bar_advances_over_the_episodes(on_a_terminal: Flown) -> None:
    drawn = [(int(m["done"]), int(m["total"])) for m in BAR.finditer(on_a_terminal.raw)]
    # In order, each count once (closing the bar draws its last count again).
    counts = [done for i, (done, _) in enumerate(drawn) if i == 0 or drawn[i - 1][0] != done]

    assert {total for _, total in drawn} == {3}
    assert counts == [0, 1, 2]


def test_terminal_screen_after_the_run_keeps_each_row_in_place(on_a_terminal: Flown) -> None:
    rows = screen(on_a_terminal.raw)

    assert len(rows) == 5, rows
    assert (m := BAR.fullmatch(rows[0])) and (m["done"], m["total"]) == ("2", "3"), rows
    assert [UavRow.parse(r) for r in rows[1:4]] == END_UAVS, rows
    assert server_fields(rows[4]) == up_fields(2, 1, 5, 1, 1), rows


@pytest.mark.parametrize("tty", [False, True], ids=["log", "terminal"])
def test_no_progress_writes_nothing(tmp_path: Path, tty: bool) -> None:
    run = new_run(tmp_path)
    stream = Terminal() if tty else io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "stderr", stream)
        with TerminalView(run, enabled=False) as view:
            run.state.new_episode(0, TRUTH)
            run.state.time_out()
            run.state.finish_episode()
            view.episode_done(1)

    assert stream.getvalue() == ""


# -- the fields ------------------------------------------------------------------------


@pytest.fixture()
def five_uavs(tmp_path: Path) -> SwarmStatus:
    """Mid-episode on the simulator: UAV 1 arrived, 2 crashed, 3 searching, 4's companion
    died (restarting), 5 not heard from since it started."""
    run = new_run(tmp_path, n=5)
    state = run.state
    state.new_episode(0, TRUTH)
    for line in (decision([17.0, 6.0, 10.0], 12.5), ARRIVED):
        state.take_line(0, line)
    for line in (decision([0.0, 0.0, 10.0], -3.25), COLLISION):
        state.take_line(1, line)
    state.take_line(2, decision([8.0, 10.0, 10.0], 0.5, mode="GUIDED"))
    state.take_line(3, decision([10.0, 0.0, 10.0], 0.25))
    state.died(3, 2)
    return run.status()


@pytest.mark.parametrize(
    ("index", "expected"),
    [
        (0, UavRow(1, "arrived", "OFFBOARD", "5.0 m", "12.50")),  # (3, 4, 0) from the source
        (1, UavRow(2, "crashed", "OFFBOARD", "22.4 m", "-3.25")),  # (20, 10, 0): 22.36
        (2, UavRow(3, "searching", "GUIDED", "12.0 m", "0.50")),
        (3, UavRow(4, "restarting", "OFFBOARD", "14.1 m", "0.25", restarts=2)),
        (4, UavRow(5, "starting", "-", "-", "-")),
    ],
    ids=["arrived", "crashed", "searching", "companion-died", "never-heard"],
)
def test_uav_line_shows_state_mode_distance_and_score(
    five_uavs: SwarmStatus, index: int, expected: UavRow
) -> None:
    assert UavRow.parse(uav_line(five_uavs.uavs[index])) == expected


def test_uav_line_on_real_vehicles_has_no_distance(tmp_path: Path) -> None:
    # With --vehicle the run has no ground truth: where the source is, nobody knows.
    run = new_run(tmp_path, vehicles=("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14551"))
    run.state.new_episode(0, None)
    run.state.take_line(0, decision([17.0, 6.0, 10.0], 3.5, mode="GUIDED"))

    rows = [UavRow.parse(uav_line(u)) for u in run.status().uavs]

    assert rows == [
        UavRow(1, "searching", "GUIDED", "-", "3.50"),
        UavRow(2, "starting", "-", "-", "-"),
    ]


@pytest.mark.parametrize(
    ("status", "expected"),
    [
        (
            server(round_id=5, version=4, accepted=9, duplicates=2, rejected=1),
            up_fields(5, 4, 9, 2, 1),
        ),
        (
            server(round_id=7, version=6, accepted=12, rejected=3, restarts=1),
            up_fields(7, 6, 12, 0, 3, restarts=1),
        ),
    ],
    ids=["up", "up-after-a-restart"],
)
def test_server_line_shows_round_version_and_counters(
    tmp_path: Path, status: ServerStatus, expected: dict[str, str | None]
) -> None:
    run = new_run(tmp_path)
    run.state.server = status  # as poll_server stores it

    assert server_fields(server_line(run.status())) == expected


def test_server_line_says_down_rather_than_the_last_counters(tmp_path: Path) -> None:
    never_up, was_up = new_run(tmp_path / "a"), new_run(tmp_path / "b")
    never_up.state.server_down(URL, 1)  # died before its first status
    was_up.state.server = server(round_id=3, version=2, accepted=4)
    was_up.state.server_down(URL, 2)

    lines = [server_line(r.status()) for r in (never_up, was_up)]

    downs = [SERVER_DOWN.fullmatch(t) for t in lines]
    assert [None if m is None else m["restarts"] for m in downs] == ["1", "2"], lines


def test_server_line_without_learning_says_so(tmp_path: Path) -> None:
    run = new_run(tmp_path, learn=False)

    assert SERVER_NONE.fullmatch(server_line(run.status(), learning=False))
    # A learning run before the server's first status says it waits, not "not learning".
    assert "waiting" in server_line(new_run(tmp_path / "learn").status(), learning=True)


def test_server_line_of_an_async_server_has_no_none_round(tmp_path: Path) -> None:
    run = new_run(tmp_path)
    run.state.server = server(round_id=None, version=8, accepted=20, mode="async")

    line = server_line(run.status())

    assert "version 8" in line and "accepted 20" in line
    assert "None" not in line, line
