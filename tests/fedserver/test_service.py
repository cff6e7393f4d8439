"""The real ``fedserver serve`` process on loopback, driven by real ``FedClient``s over HTTP."""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fedhelpers import ServerFactory, nudged, small_model, token

from fedserver.client import FedClient, Rejected, RetryPolicy, Unreachable
from fedserver.codec import checksum, encode
from fedserver.strategy import fedavg
from fedserver.weights import NamedArrays
from fedserver.wire import MEDIA_TYPES, encode_wire


def clients_of(url: str | list[str], n: int = 3, **kw: object) -> list[FedClient]:
    return [FedClient(url, f"uav{i + 1}", **kw) for i in range(n)]  # type: ignore[arg-type]


def wait_for(predicate, timeout: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)


def test_a_full_round_with_three_clients_publishes_the_weighted_mean(
    serve: ServerFactory,
) -> None:
    server = serve(clients=3)
    clients = clients_of(server.url)
    base = clients[0].fetch_model()
    assert base is not None and base.version == 0
    locals_ = [nudged(base.arrays, 0.01 * (i + 1)) for i in range(3)]
    experience = [100.0, 200.0, 700.0]

    receipts = [
        c.upload(m, base_version=0, experience=e, round_id=0)
        for c, m, e in zip(clients, locals_, experience, strict=True)
    ]

    assert [r.status for r in receipts] == ["accepted"] * 3
    assert receipts[-1].version == 1  # the last upload closed the round
    new = clients[1].fetch_model()
    assert new is not None and new.version == 1
    expected = fedavg(list(zip(locals_, experience, strict=True)))
    for name in expected:
        np.testing.assert_array_equal(new.arrays[name], expected[name])
    assert new.metadata["format"] == "test"  # the initial model's metadata travels on
    info = clients[0].round(0)
    assert info["status"] == "aggregated" and info["new_version"] == 1
    assert clients[0].status()["round"]["round_id"] == 1
    assert clients[2].fetch_model(known=new) is None  # conditional GET: 304
    assert clients[0].bytes_sent == len(encode(locals_[0]))


def test_participation_ratio_is_honoured_over_many_rounds(serve: ServerFactory) -> None:
    server = serve(clients=3, overrides=["federation.participation_ratio=0.67"])
    clients = {f"uav{i + 1}": c for i, c in enumerate(clients_of(server.url))}
    counts = dict.fromkeys(clients, 0)
    refused = 0
    for r in range(12):
        st = clients["uav1"].status()
        selected = st["round"]["selected"]
        assert st["round"]["round_id"] == r and len(selected) == 2
        for cid in selected:
            counts[cid] += 1
        left_out = next(c for c in clients if c not in selected)
        with pytest.raises(Rejected) as err:
            clients[left_out].upload(
                nudged(small_model(), 0.001), base_version=st["version"], experience=1.0, round_id=r
            )
        assert err.value.status == 409 and err.value.code == "not_selected"
        refused += 1
        for cid in selected:
            clients[cid].upload(
                nudged(small_model(), 0.001), base_version=st["version"], experience=1.0, round_id=r
            )
        assert clients["uav1"].round(r)["status"] == "aggregated"

    assert sum(counts.values()) == 24
    assert all(n >= 4 for n in counts.values())  # each of the three is drawn in turn
    assert clients["uav1"].status()["rejected"] == refused


def upload_to_open_round(client: FedClient, arrays: NamedArrays) -> int:
    """Upload (base version 0) to the open round; its id. With a short deadline an empty
    round may close before the upload gets there on a busy host (the deadline counts from
    its opening until its first upload), and the next one is open then."""
    for _ in range(5):
        rid = int(client.status()["round"]["round_id"])
        try:
            client.upload(arrays, base_version=0, experience=1.0, round_id=rid)
            return rid
        except Rejected as late:
            assert late.code == "round_closed"
    pytest.fail("no upload reached an open round in 5 tries")


def test_deadline_with_a_missing_client(serve: ServerFactory) -> None:
    server = serve(clients=3, overrides=["federation.server.round_deadline_s=1.0"])
    c1, c2, _ = clients_of(server.url)
    m1, m2 = nudged(small_model(), 0.01), nudged(small_model(), 0.03)
    rid = upload_to_open_round(c1, m1)
    c2.upload(m2, base_version=0, experience=1.0, round_id=rid)
    assert c1.status()["round"]["uploaded"] == ["uav1", "uav2"]

    wait_for(lambda: c1.round(rid)["status"] != "open", timeout=5.0)

    info = c1.round(rid)
    assert info["status"] == "aggregated" and "2 of 3" in info["note"]
    model = c1.fetch_model()
    assert model is not None and model.version == 1
    np.testing.assert_allclose(
        model.arrays["actor.bias"], (m1["actor.bias"] + m2["actor.bias"]) / 2
    )


def test_deadline_without_quorum_closes_the_round_without_a_model(serve: ServerFactory) -> None:
    server = serve(
        clients=3,
        overrides=["federation.server.round_deadline_s=0.5", "federation.server.quorum=2"],
    )
    c1 = clients_of(server.url)[0]
    rid = upload_to_open_round(c1, nudged(small_model(), 0.01))

    wait_for(lambda: c1.round(rid)["status"] != "open", timeout=5.0)

    info = c1.round(rid)
    assert info["status"] == "failed" and info["new_version"] is None
    assert "quorum 2" in info["note"] and "1 of 3 uploads" in info["note"]
    st = c1.status()
    assert st["version"] == 0 and st["round"]["round_id"] > rid  # the next round is open
    with pytest.raises(Rejected) as err:  # the failed round takes nothing more
        c1.upload(nudged(small_model(), 0.02), base_version=0, experience=1.0, round_id=rid)
    assert err.value.status == 409 and err.value.code == "round_closed"


def test_async_mode_weights_a_stale_update_down(serve: ServerFactory) -> None:
    server = serve(
        clients=3,
        overrides=[
            "federation.server.mode=async",
            "federation.server.async_buffer=2",
            "federation.server.staleness_exponent=1.0",
        ],
    )
    c1, c2, c3 = clients_of(server.url)
    v0 = small_model()
    c1.upload(nudged(v0, 0.02), base_version=0, experience=1.0)
    r = c2.upload(nudged(v0, 0.04), base_version=0, experience=1.0)
    assert r.version == 1
    v1 = c1.fetch_model()
    assert v1 is not None
    np.testing.assert_allclose(v1.arrays["actor.bias"], v0["actor.bias"] + 0.03, atol=1e-6)

    # uav3 trained from v0 (one version behind), uav1 from v1: equal experience, but the
    # stale delta weighs (1 + 1)^-1 = 1/2 of the fresh one.
    stale = c3.upload(nudged(v0, 0.30), base_version=0, experience=1.0)
    fresh = c1.upload(nudged(v1.arrays, 0.06), base_version=1, experience=1.0)

    assert stale.staleness == 1 and fresh.version == 2
    v2 = c1.fetch_model()
    assert v2 is not None
    expected = v1.arrays["actor.bias"] + (0.5 * 0.30 + 1.0 * 0.06) / 1.5
    np.testing.assert_allclose(v2.arrays["actor.bias"], expected, atol=1e-5)
    assert c1.status()["mode"] == "async"


def test_the_same_update_over_two_paths_counts_once(serve: ServerFactory) -> None:
    server = serve(clients=2, ports=(0, 0))
    assert len(server.urls) == 2 and server.urls[0] != server.urls[1]
    c1 = FedClient(server.urls, "uav1")
    c2 = FedClient(server.urls[1], "uav2")
    m1, m2 = nudged(small_model(), 0.01), nudged(small_model(), 0.05)

    receipt = c1.upload(m1, base_version=0, experience=1.0, round_id=0)
    retry = c1.upload(m1, base_version=0, experience=1.0, round_id=0, key=receipt.key)
    c2.upload(m2, base_version=0, experience=1.0, round_id=0)

    assert receipt.status == "accepted" and receipt.paths_ok == 2
    assert retry.status == "duplicate"
    st = c2.status()
    assert st["accepted"] == 2 and st["duplicates"] == 3 and st["version"] == 1
    model = c2.fetch_model()
    assert model is not None
    np.testing.assert_allclose(
        model.arrays["actor.bias"], (m1["actor.bias"] + m2["actor.bias"]) / 2
    )
    assert c1.bytes_sent == 4 * len(encode(m1))  # every copy counted, two paths, twice


def raw_upload(
    url: str,
    body: bytes,
    *,
    client: str = "uav1",
    tok: str | None = None,
    base: int = 0,
    round_id: int = 0,
    key: str = "k1",
    digest: str | None = None,
    media: str = MEDIA_TYPES["f32"],
) -> httpx.Response:
    headers = {
        "Content-Type": media,
        "X-Client-Id": client,
        "X-Base-Version": str(base),
        "X-Round": str(round_id),
        "X-Experience": "1.0",
        "Idempotency-Key": key,
        "X-Checksum-Sha256": digest or checksum(body),
    }
    if tok is not None:
        headers["Authorization"] = f"Bearer {tok}"
    return httpx.post(f"{url}/v1/updates", content=body, headers=headers)


def test_every_bad_input_is_refused_with_its_status_and_never_aggregated(
    serve: ServerFactory, tokens_file: Path
) -> None:
    server = serve(
        tokens=tokens_file,
        overrides=[
            "federation.server.max_body_bytes=65536",
            "federation.server.max_update_ratio=0.5",
        ],
    )
    url = server.url
    good = nudged(small_model(), 0.01)
    body = encode(good)
    wrong_shape = {**good, "actor.bias": np.zeros(5, np.float32)}
    with_nan = {**good, "actor.bias": np.full(4, np.nan, np.float32)}
    far = nudged(small_model(), 100.0)
    cases = [
        (dict(), 401, "unauthorized"),
        (dict(tok="not-a-token-of-anyone"), 401, "unauthorized"),
        (dict(tok=token(2)), 403, "forbidden"),
        (dict(tok=token(1), client="uav9"), 403, "forbidden"),
        (dict(tok=token(1), body=encode(wrong_shape)), 422, "incompatible_update"),
        (dict(tok=token(1), body=encode(with_nan)), 422, "incompatible_update"),
        (dict(tok=token(1), body=encode(far)), 422, "update_out_of_bounds"),
        (dict(tok=token(1), digest="0" * 64), 400, "checksum_mismatch"),
        (dict(tok=token(1), body=b"\x00" * 100), 400, "malformed_weights"),
        (dict(tok=token(1), body=b"\x80" * 70000), 413, "too_large"),
        (dict(tok=token(1), media="application/python-pickle"), 415, "unsupported_format"),
        (dict(tok=token(1), base=7), 409, "unknown_base_version"),
        (dict(tok=token(1), round_id=3), 409, "round_closed"),
    ]
    for i, (kw, status, code) in enumerate(cases):
        payload = kw.pop("body", body)
        resp = raw_upload(url, payload, key=f"bad-{i}", **kw)  # type: ignore[arg-type]
        assert (resp.status_code, resp.json()["error"]) == (status, code), (kw, resp.text)
        assert resp.json()["detail"]
    missing = httpx.post(
        f"{url}/v1/updates", content=body, headers={"Authorization": f"Bearer {token(1)}"}
    )
    assert missing.status_code == 400 and "x-client-id" in missing.json()["detail"]

    st = httpx.get(f"{url}/v1/status", headers={"Authorization": f"Bearer {token(1)}"}).json()
    assert st["accepted"] == 0 and st["version"] == 0 and st["round"]["uploaded"] == []
    # A key taken by uav1 cannot be reused by uav2; then the round completes untouched.
    assert raw_upload(url, body, tok=token(1), key="shared").status_code == 202
    clash = raw_upload(
        url, encode(nudged(small_model(), 0.02)), client="uav2", tok=token(2), key="shared"
    )
    assert (clash.status_code, clash.json()["error"]) == (409, "key_conflict")
    for i in (2, 3):
        assert (
            raw_upload(url, body, client=f"uav{i}", tok=token(i), key=f"ok-{i}").status_code == 202
        )
    model = FedClient(url, "uav1", token(1)).fetch_model()
    assert model is not None and model.version == 1
    np.testing.assert_array_equal(model.arrays["actor.bias"], good["actor.bias"])
    assert httpx.get(f"{url}/v1/model").status_code == 401
    assert httpx.get(f"{url}/v1/health").status_code == 200


def test_kill_9_mid_round_loses_nothing_and_the_round_goes_on(
    serve: ServerFactory, tmp_path: Path
) -> None:
    server = serve(clients=3)
    c1, c2, _ = clients_of(server.url)
    m = [nudged(small_model(), 0.01 * (i + 1)) for i in range(3)]
    r1 = c1.upload(m[0], base_version=0, experience=1.0, round_id=0)
    c2.upload(m[1], base_version=0, experience=3.0, round_id=0)

    server.kill()
    with pytest.raises(Unreachable):
        FedClient(server.url, "uav3", retry=RetryPolicy(attempts=1, timeout_s=1.0)).status()
    again = serve(clients=3, init_model=None)  # same state folder, no initial model needed

    survivors = FedClient(again.url, "uav1")
    st = survivors.status()
    assert st["version"] == 0 and st["round"]["round_id"] == 0
    assert st["round"]["uploaded"] == ["uav1", "uav2"]
    # uav1 never heard its answer and retries with the same key: the server knows it.
    retry = FedClient(again.url, "uav1").upload(
        m[0], base_version=0, experience=1.0, round_id=0, key=r1.key
    )
    assert retry.status == "duplicate"
    FedClient(again.url, "uav3").upload(m[2], base_version=0, experience=1.0, round_id=0)
    model = survivors.fetch_model()
    assert model is not None and model.version == 1
    expected = fedavg([(m[0], 1.0), (m[1], 3.0), (m[2], 1.0)])
    np.testing.assert_array_equal(model.arrays["actor.weight"], expected["actor.weight"])

    again.kill()
    third = serve(clients=3, init_model=None)
    assert FedClient(third.url, "uav1").fetch_model(version=1) is not None  # published survives
    assert FedClient(third.url, "uav1").status()["round"]["round_id"] == 1


def test_a_client_retries_until_a_restarted_server_answers(
    serve: ServerFactory, tmp_path: Path
) -> None:
    server = serve(clients=1, ports=(0,))
    port = int(server.url.rsplit(":", 1)[1])
    server.kill()
    client = FedClient(
        server.url, "uav1", retry=RetryPolicy(attempts=40, backoff_s=0.1, max_backoff_s=0.3)
    )
    result: dict[str, object] = {}
    worker = threading.Thread(
        target=lambda: result.update(
            r=client.upload(nudged(small_model(), 0.01), base_version=0, experience=1.0, round_id=0)
        )
    )
    worker.start()
    time.sleep(0.5)
    serve(clients=1, ports=(port,), init_model=None)
    worker.join(30)

    assert result["r"].status == "accepted"  # type: ignore[attr-defined]
    assert client.status()["version"] == 1


def test_ten_concurrent_clients_in_one_round(serve: ServerFactory) -> None:
    server = serve(clients=10)
    clients = clients_of(server.url, 10)
    models = [nudged(small_model(), 0.001 * i) for i in range(10)]
    errors: list[BaseException] = []

    def send(i: int) -> None:
        try:
            clients[i].upload(models[i], base_version=0, experience=float(i + 1), round_id=0)
        except BaseException as err:
            errors.append(err)

    threads = [threading.Thread(target=send, args=(i,)) for i in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)

    assert errors == []
    st = clients[0].status()
    assert st["accepted"] == 10 and st["version"] == 1
    model = clients[0].fetch_model()
    assert model is not None
    expected = fedavg([(m, float(i + 1)) for i, m in enumerate(models)])
    np.testing.assert_array_equal(model.arrays["actor.weight"], expected["actor.weight"])


def test_the_compact_wire_format_goes_both_ways(serve: ServerFactory) -> None:
    server = serve(clients=1)
    client = FedClient(server.url, "uav1", wire="f16z")
    local = nudged(small_model(), 0.01)

    client.upload(local, base_version=0, experience=1.0, round_id=0)
    model = client.fetch_model()

    assert model is not None and model.version == 1
    np.testing.assert_allclose(model.arrays["actor.weight"], local["actor.weight"], rtol=1e-3)
    assert client.bytes_sent == len(encode_wire(local, "f16z"))


def test_starting_a_server_leaves_no_folder_behind(
    serve: ServerFactory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Every start made a temporary folder for the ready file and left it (846 piled up in
    # /tmp over a few sessions of tests). A temporary folder of this test's own, so that
    # servers that other processes start meanwhile in /tmp are not counted.
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    server = serve()
    assert server.url.startswith("http://127.0.0.1:")
    assert list(tmp_path.glob("fedserver-ready-*")) == [], "the ready folder outlived the start"
    server.stop()
    assert list(tmp_path.glob("fedserver-ready-*")) == []
