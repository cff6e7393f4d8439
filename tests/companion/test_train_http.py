"""The offline trainer federating through the real server and client on loopback."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from companion.offline.train import train
from missions import load_mission


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_http_federation_gives_the_same_models_as_the_channel(tmp_path: Path) -> None:
    mission = load_mission("quick", {"federation.server.keep_models": 3})

    by_channel = train(mission, episodes=3, seed=5, out_dir=tmp_path / "channel", progress=False)
    by_http = train(
        mission, episodes=3, seed=5, out_dir=tmp_path / "http", progress=False, federation="http"
    )

    for name, arr in by_channel.global_weights.items():
        np.testing.assert_array_equal(by_http.global_weights[name], arr, err_msg=name)
    channel_rows, http_rows = _rows(by_channel.csv_path), _rows(by_http.csv_path)
    assert [r["score"] for r in channel_rows] == [r["score"] for r in http_rows]
    sent = [int(r["bytes_sent"]) for r in http_rows]
    assert all(s > 0 for s in sent)  # every UAV really uploaded, every round
    state = tmp_path / "http" / "fedserver" / "state"
    assert len(list((state / "models").glob("v*.safetensors"))) == 3  # 1 + 3 made, 3 kept
    assert list((state / "uploads").iterdir()) == []  # settled uploads leave no files


def test_two_paths_over_http_send_every_update_twice(tmp_path: Path) -> None:
    mission = load_mission("quick", {"federation.send_paths": 2})
    one = load_mission("quick")

    two_paths = train(
        mission, episodes=2, seed=1, out_dir=tmp_path / "two", federation="http", progress=False
    )
    one_path = train(
        one, episodes=2, seed=1, out_dir=tmp_path / "one", federation="http", progress=False
    )

    sent2 = sum(int(r["bytes_sent"]) for r in _rows(two_paths.csv_path))
    sent1 = sum(int(r["bytes_sent"]) for r in _rows(one_path.csv_path))
    assert sent2 == 2 * sent1
    for name, arr in one_path.global_weights.items():  # the server counted each once
        np.testing.assert_array_equal(two_paths.global_weights[name], arr)


def test_http_federation_refuses_a_lossy_mission(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        ["train", "--mission", "quick", "--episodes", "1", "--federation", "http",
         "--set", "federation.upload_loss=0.2", "--out", str(tmp_path), "--no-progress"]
    )  # fmt: skip

    assert code == 2
    assert "upload_loss" in capsys.readouterr().err
