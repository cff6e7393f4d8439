"""UploadInbox: one upload per client per round, duplicates counted, stale rounds refused."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver import (
    ConflictingUpload,
    IncompatibleUpdate,
    NamedArrays,
    StaleUpdate,
    UploadInbox,
    fedavg,
)


def _model(value: float) -> NamedArrays:
    return {"actor.0.bias": np.full(3, value, dtype=np.float32)}


def test_same_update_over_two_paths_counts_once() -> None:
    inbox = UploadInbox(round_id=7)
    model = _model(1.0)

    first = inbox.offer(2, 7, model, 10.0)
    second = inbox.offer(2, 7, model, 10.0)

    assert (first, second) == (True, False)
    assert inbox.duplicates == 1
    assert inbox.clients() == (2,)
    assert len(inbox.updates()) == 1


def test_second_copy_with_another_key_is_still_a_duplicate() -> None:
    inbox = UploadInbox(round_id=0)

    assert inbox.offer(1, 0, _model(1.0), 1.0, key="path-a")
    assert not inbox.offer(1, 0, _model(1.0), 1.0, key="path-b")
    assert not inbox.offer(1, 0, _model(1.0), 1.0, key="path-a")

    assert inbox.duplicates == 2


def test_first_copy_wins() -> None:
    inbox = UploadInbox(round_id=0)

    inbox.offer(1, 0, _model(1.0), 1.0)
    inbox.offer(1, 0, _model(9.0), 5.0)

    ((arrays, weight),) = inbox.updates()
    assert weight == 1.0
    np.testing.assert_array_equal(arrays["actor.0.bias"], _model(1.0)["actor.0.bias"])


def test_key_of_another_client_is_a_conflict() -> None:
    inbox = UploadInbox(round_id=0)
    inbox.offer(1, 0, _model(1.0), 1.0, key="k")

    with pytest.raises(ConflictingUpload, match=r"client 2: .*'k' was already used by client 1"):
        inbox.offer(2, 0, _model(1.0), 1.0, key="k")


@pytest.mark.parametrize("round_id", [2, 4])
def test_stale_round_is_rejected(round_id: int) -> None:
    inbox = UploadInbox(round_id=3)

    with pytest.raises(StaleUpdate, match=f"round {round_id}, but round 3 is being collected"):
        inbox.offer(5, round_id, _model(1.0), 1.0)
    assert inbox.clients() == ()


def test_updates_are_in_client_order_whatever_the_arrival() -> None:
    inbox = UploadInbox(round_id=0)
    for client in (3, 0, 2):
        inbox.offer(client, 0, _model(float(client)), float(client + 1))

    assert inbox.clients() == (0, 2, 3)
    assert [w for _, w in inbox.updates()] == [1.0, 3.0, 4.0]


def test_updates_feed_a_strategy() -> None:
    inbox = UploadInbox(round_id=0)
    inbox.offer(0, 0, _model(0.0), 1.0)
    inbox.offer(1, 0, _model(4.0), 3.0)
    inbox.offer(1, 0, _model(4.0), 3.0)

    out = fedavg(inbox.updates())

    np.testing.assert_array_equal(out["actor.0.bias"], np.full(3, 3.0, np.float32))


def test_incompatible_upload_is_refused_and_the_round_goes_on() -> None:
    inbox = UploadInbox(round_id=0, reference=_model(0.0))
    bad = {"actor.0.bias": np.zeros(4, np.float32)}

    with pytest.raises(IncompatibleUpdate, match=r"client 1: tensor 'actor.0.bias' has shape"):
        inbox.offer(1, 0, bad, 1.0)

    assert inbox.offer(1, 0, _model(1.0), 1.0)  # a later good copy is still accepted
    assert inbox.offer(2, 0, _model(2.0), 1.0)
    assert inbox.clients() == (1, 2)


@pytest.mark.parametrize("weight", [-1.0, float("nan")])
def test_bad_weight_is_refused(weight: float) -> None:
    inbox = UploadInbox(round_id=0)

    with pytest.raises(ValueError, match=r"client 4: weight must be finite and non-negative"):
        inbox.offer(4, 0, _model(1.0), weight)
    assert len(inbox) == 0
