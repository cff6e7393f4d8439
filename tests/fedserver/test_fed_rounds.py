"""The round coordinator without sockets: a driven clock, and crashes at the worst moments."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fedhelpers import nudged, small_model

from fedserver.errors import NotSelected, OutOfRange, StaleUpdate, TooStale, UnknownBaseVersion
from fedserver.rounds import Coordinator, Upload, select_clients
from fedserver.store import Store
from fedserver.strategy import fedavg
from missions import load_mission

CLIENTS = ["uav1", "uav2", "uav3"]


def coordinator(tmp_path: Path, now: float = 1000.0, **overrides: object) -> Coordinator:
    fed = load_mission("quick", dict(overrides)).federation
    return Coordinator(
        fed, CLIENTS, Store(tmp_path / "state"), now=now, initial_model=small_model()
    )


def upload(
    client: str, amount: float, *, round_id: int | None = 0, base: int = 0, key: str | None = None
) -> Upload:
    return Upload(
        client=client,
        arrays=nudged(small_model(), amount),
        base_version=base,
        experience=1.0,
        key=key or f"{client}-{round_id}-{amount}",
        checksum="0" * 64,
        round_id=round_id,
    )


def test_selection_is_reproducible_and_the_right_size() -> None:
    draws = [tuple(select_clients(CLIENTS, 0.67, seed=3, round_id=r)) for r in range(30)]

    assert draws == [tuple(select_clients(CLIENTS, 0.67, seed=3, round_id=r)) for r in range(30)]
    assert all(len(d) == 2 for d in draws) and len(set(draws)) == 3


def test_a_crash_between_the_model_file_and_the_ledger_redoes_the_round(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    coord = coordinator(tmp_path)
    coord.offer(upload("uav1", 0.01), now=1001.0)
    coord.offer(upload("uav2", 0.02), now=1001.0)

    def crash(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt("power lost after the model file was written")

    monkeypatch.setattr(Store, "record_model", crash)
    with pytest.raises(KeyboardInterrupt):
        coord.offer(upload("uav3", 0.03), now=1002.0)
    monkeypatch.undo()
    assert (tmp_path / "state" / "models" / "v000001.safetensors").exists()  # an orphan

    restarted = coordinator(tmp_path, now=1003.0)

    assert restarted.version == 1  # the round had all its uploads and closed on restart
    expected = fedavg([(nudged(small_model(), a), 1.0) for a in (0.01, 0.02, 0.03)])
    np.testing.assert_array_equal(restarted.global_model["actor.bias"], expected["actor.bias"])
    assert restarted.store.round(0) is not None and restarted.store.round(0).status == "aggregated"  # type: ignore[union-attr]


def test_a_restart_after_the_deadline_closes_the_round_at_once(tmp_path: Path) -> None:
    coord = coordinator(tmp_path, **{"federation.server.round_deadline_s": 5.0})
    coord.offer(upload("uav1", 0.01), now=1001.0)

    later = coordinator(tmp_path, now=1010.0, **{"federation.server.round_deadline_s": 5.0})
    later.tick(1010.0)

    assert later.version == 1
    assert later.status(1010.0)["round"]["round_id"] == 1


def test_a_round_waits_its_deadline_from_its_first_upload_so_a_long_sortie_is_one_round(
    tmp_path: Path,
) -> None:
    # A sortie longer than the deadline: the round opened at 1000 (deadline 5 s), the first
    # UAV uploads at 1012, the second at 1015, the third never.
    coord = coordinator(tmp_path, **{"federation.server.round_deadline_s": 5.0})
    coord.tick(1005.5)  # no upload: the round closes empty at its deadline, as before
    assert coord.store.round(0).status == "failed"  # type: ignore[union-attr]
    coord.offer(upload("uav1", 0.01, round_id=1), now=1012.0)
    coord.tick(1015.0)
    assert coord.status(1015.0)["round"]["deadline"] == 1017.0  # 5 s after the first upload
    coord.offer(upload("uav2", 0.03, round_id=1), now=1015.0)
    coord.tick(1016.9)
    assert coord.version == 0  # both in, uav3 still awaited

    restarted = coordinator(tmp_path, now=1016.95, **{"federation.server.round_deadline_s": 5.0})
    assert restarted.status(1016.95)["round"]["deadline"] == 1017.0  # the same after a restart
    restarted.tick(1017.1)

    assert restarted.version == 1 and "2 of 3" in restarted.store.round(1).note  # type: ignore[union-attr]
    expected = fedavg([(nudged(small_model(), a), 1.0) for a in (0.01, 0.03)])
    np.testing.assert_array_equal(restarted.global_model["actor.bias"], expected["actor.bias"])


def test_a_deadline_from_the_rounds_opening_splits_a_long_sortie(tmp_path: Path) -> None:
    settings = {
        "federation.server.round_deadline_s": 5.0,
        "federation.server.round_deadline_from": "open",
    }
    coord = coordinator(tmp_path, **settings)  # type: ignore[arg-type]
    coord.offer(upload("uav1", 0.01), now=1003.0)
    coord.tick(1005.1)  # 5 s after the opening: uav1's upload alone makes version 1

    assert coord.version == 1 and "1 of 3" in coord.store.round(0).note  # type: ignore[union-attr]


def test_a_clipped_mean_round_cuts_the_long_upload_to_the_median_step(tmp_path: Path) -> None:
    coord = coordinator(tmp_path, **{"federation.strategy": "clipped_mean"})
    for client, amount in zip(CLIENTS, (0.01, 0.02, 0.2), strict=True):
        coord.offer(upload(client, amount), now=1001.0)

    assert coord.version == 1
    base = small_model()
    for name, value in coord.global_model.items():  # steps 0.01, 0.02 and 0.2 cut to 0.02
        step = (np.float32(0.01) + np.float32(0.02) + np.float32(0.02)) / 3
        np.testing.assert_allclose(value, base[name] + step, atol=2e-6)


def test_round_rules(tmp_path: Path) -> None:
    coord = coordinator(tmp_path, **{"federation.participation_ratio": 0.34})
    selected = coord.status(1000.0)["round"]["selected"]
    other = next(c for c in CLIENTS if c not in selected)

    with pytest.raises(NotSelected):
        coord.offer(upload(other, 0.01), now=1000.5)
    with pytest.raises(StaleUpdate, match="has not opened"):
        coord.offer(upload(selected[0], 0.01, round_id=4), now=1000.5)
    with pytest.raises(StaleUpdate, match="names no round"):
        coord.offer(upload(selected[0], 0.01, round_id=None), now=1000.5)
    with pytest.raises(UnknownBaseVersion):
        coord.offer(upload(selected[0], 0.01, base=3), now=1000.5)
    assert coord.offer(upload(selected[0], 0.01), now=1000.5).version == 1
    assert coord.rejected == 4 and coord.accepted == 1


def test_async_refuses_an_update_older_than_max_staleness(tmp_path: Path) -> None:
    coord = coordinator(
        tmp_path,
        **{
            "federation.server.mode": "async",
            "federation.server.async_buffer": 1,
            "federation.server.max_staleness": 1,
        },
    )
    coord.offer(upload("uav1", 0.01, round_id=None), now=1001.0)
    coord.offer(upload("uav2", 0.01, round_id=None, base=1), now=1002.0)
    assert coord.version == 2

    with pytest.raises(TooStale, match="2 versions behind"):
        coord.offer(upload("uav3", 0.01, round_id=None, base=0), now=1003.0)


def test_settled_upload_files_go_and_keep_models_prunes_old_versions(tmp_path: Path) -> None:
    coord = coordinator(tmp_path, **{"federation.server.keep_models": 2})
    for r in range(3):
        for i, c in enumerate(CLIENTS):
            coord.offer(upload(c, 0.001 * (i + 1), round_id=r, base=r), now=1001.0 + r)

    assert coord.version == 3
    assert list((tmp_path / "state" / "uploads").iterdir()) == []
    kept = sorted(p.name for p in (tmp_path / "state" / "models").iterdir())
    assert kept == ["v000002.safetensors", "v000003.safetensors"]
    with pytest.raises(UnknownBaseVersion):
        coord.offer(upload("uav1", 0.01, round_id=3, base=1), now=1010.0)
    restarted = coordinator(tmp_path, now=1011.0, **{"federation.server.keep_models": 2})
    assert sorted(restarted.model_checksums) == [2, 3]
    # A retry of a settled upload is still a duplicate, though its file is gone.
    assert (
        restarted.offer(upload("uav1", 0.001, round_id=0, base=0), now=1012.0).status == "duplicate"
    )


@pytest.mark.parametrize("experience", [1e308, float("inf"), float("nan"), 0.0, -1.0, 2e9])
def test_an_experience_weight_out_of_range_is_refused(tmp_path: Path, experience: float) -> None:
    coord = coordinator(tmp_path)
    bad = dataclasses.replace(upload("uav1", 0.01), experience=experience)

    with pytest.raises(OutOfRange, match="max_experience"):
        coord.offer(bad, now=1000.5)

    assert coord.accepted == 0 and coord.refusals == {"bad_request": 1}


def test_counters_are_in_the_ledger_and_survive_a_restart(tmp_path: Path) -> None:
    coord = coordinator(tmp_path)
    coord.offer(upload("uav1", 0.01), now=1000.5)
    coord.offer(upload("uav1", 0.01), now=1000.6)  # the same key again: a duplicate
    with pytest.raises(UnknownBaseVersion):
        coord.offer(upload("uav2", 0.01, base=9), now=1000.7)
    coord.count_refusal("unauthorized")

    restarted = coordinator(tmp_path, now=1001.0)

    assert (restarted.accepted, restarted.duplicates) == (1, 1)
    assert restarted.refusals == {"unauthorized": 1, "unknown_base_version": 1}
    assert restarted.rejected == 2


def test_temporary_files_of_a_killed_write_are_swept_when_the_folder_opens(
    tmp_path: Path,
) -> None:
    coord = coordinator(tmp_path)
    coord.store.close()
    state = tmp_path / "state"
    orphans = [
        state / "models" / ".v000001.safetensors.k2j3h4.tmp",
        state / "uploads" / ".00000001.safetensors.a8b9c0.tmp",
        state / ".ready.json.tmp",
    ]
    for path in orphans:
        path.write_bytes(b"half a file")
    kept = state / "models" / "v000000.safetensors"

    store = Store(state)

    assert sorted(store.swept) == sorted(orphans)
    assert not any(p.exists() for p in orphans) and kept.exists()
