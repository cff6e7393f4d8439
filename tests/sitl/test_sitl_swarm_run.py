"""``companion swarm --vehicle URL``: the swarm run attached to real autopilots instead of
the simulator: two cold ArduCopter SITLs, learning (from a trained checkpoint) and
federating through the run's own fedserver, one sortie (the run asks the operator before
any further one)."""

from __future__ import annotations

import csv
import json
import subprocess
from collections.abc import Callable
from pathlib import Path

import pymap3d
import pytest
from sitlhelpers import CHECKPOINT, COMPANION, ORIGIN, SOURCE_SET, ArduSitl, track_enu

HOMES_EN = ((-6.0, 4.0), (4.0, 10.0))


@pytest.mark.slow
def test_a_swarm_run_flies_two_real_autopilots_and_federates(
    sitls: Callable[..., ArduSitl], tmp_path: Path
) -> None:
    started = []
    for i, (east, north) in enumerate(HOMES_EN):
        lat, lon, _ = pymap3d.enu2geodetic(east, north, 0.0, *ORIGIN)
        home = (float(lat), float(lon), ORIGIN[2], 0.0)
        started.append(sitls(instance=i, sysid=i + 1, speedup=5.0, home=home))
    out = tmp_path / "run"
    argv = [COMPANION, "swarm", "--mission", "quick", "--episodes", "1", "--gas", "virtual",
            "--out", str(out), "--no-page", "--no-progress", "--set", SOURCE_SET,
            "--model", str(CHECKPOINT), "--set", "learning.horizon=8"]  # fmt: skip
    for sitl in started:
        argv += ["--vehicle", sitl.url(0)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with (out / "episodes.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["agent"] for r in rows] == ["0", "1"]
    assert all(r["reached"] == "1" for r in rows), rows  # the on-board arrival test
    assert all(r["source_east"] == "" for r in rows)  # a real vehicle has no ground truth
    summary = json.loads((out / "summary.json").read_text())
    assert summary["server"]["accepted"] >= 2 and summary["server"]["rejected"] == 0
    for sitl in started:  # each autopilot's own log: it flew, and landed at the end
        track = track_enu(sitl, ORIGIN)
        assert track[:, 3].max() > 5.0 and track[-1, 3] < 0.5
