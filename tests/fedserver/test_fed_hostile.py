"""The real server under attack (the issue "fedserver under attack"): a poisoned model from
two headers, memory amplification, held-open bodies, dropped clients, and the hostile
uploads that must all be refused, counted, and leave the model and the memory as they were.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import safetensors.numpy
import zstandard
from fedhelpers import (
    ServerFactory,
    memory_kib,
    nudged,
    partial_upload,
    read_answer,
    reset_peak_memory,
    small_model,
    token,
    upload_headers,
)

from fedserver.client import FedClient, RetryPolicy
from fedserver.codec import encode
from fedserver.errors import REFUSALS
from fedserver.strategy import fedavg
from fedserver.wire import MEDIA_TYPES, encode_wire


def post(url: str, body: bytes, **kw: object) -> httpx.Response:
    return httpx.post(f"{url}/v1/updates", content=body, headers=upload_headers(body, **kw))  # type: ignore[arg-type]


def status(url: str, tok: str | None = None) -> dict[str, object]:
    headers = {"Authorization": f"Bearer {tok}"} if tok else {}
    data: dict[str, object] = httpx.get(f"{url}/v1/status", headers=headers).json()
    return data


def f16z_bomb(name: str = "actor.weight", elements: int = 7_800_000) -> bytes:
    """The issue's upload: a few hundred bytes that inflate to one 15.6 MB float16 tensor."""
    raw = safetensors.numpy.save({name: np.zeros(elements, np.float16)})
    return bytes(zstandard.ZstdCompressor(level=19).compress(raw))


# -- item 1: every number from a client is bounded; aggregation cannot overflow ------------


def test_two_clients_claiming_1e308_experience_cannot_poison_the_model(
    serve: ServerFactory, tokens_file: Path
) -> None:
    server = serve(tokens=tokens_file)
    a, b = nudged(small_model(), 0.01), nudged(small_model(), 0.03)

    attack = [
        post(server.url, encode(m), client=c, tok=token(i), key=f"x{i}", experience="1e308")
        for i, (c, m) in enumerate([("uav1", a), ("uav2", b)], start=1)
    ]

    for resp in attack:
        assert resp.status_code == 400, resp.text
        assert resp.json()["error"] == "bad_request"
        assert "x-experience" in resp.json()["detail"].lower()
    st = status(server.url, token(1))
    assert st["accepted"] == 0 and st["version"] == 0
    # The federation lives on: honest updates aggregate to their weighted mean.
    for i, m in enumerate([a, b, nudged(small_model(), 0.02)], start=1):
        assert (
            post(server.url, encode(m), client=f"uav{i}", tok=token(i), key=f"h{i}").status_code
            == 202
        )
    model = FedClient(server.url, "uav1", token(1)).fetch_model()
    assert model is not None and model.version == 1
    expected = fedavg([(a, 1.0), (b, 1.0), (nudged(small_model(), 0.02), 1.0)])
    np.testing.assert_array_equal(model.arrays["actor.weight"], expected["actor.weight"])


def test_weights_near_the_float_maximum_still_give_the_weighted_mean(serve: ServerFactory) -> None:
    # Raise the bound to the float maximum: the aggregation itself must not overflow.
    server = serve(clients=2, overrides=["federation.server.max_experience=1.7e308"])
    a, b = nudged(small_model(), 0.01), nudged(small_model(), 0.03)

    for i, m in enumerate([a, b], start=1):
        resp = post(server.url, encode(m), client=f"uav{i}", key=f"k{i}", experience="1e308")
        assert resp.status_code == 202, resp.text

    model = FedClient(server.url, "uav1").fetch_model()
    assert model is not None and model.version == 1
    np.testing.assert_allclose(model.arrays["actor.bias"], (a["actor.bias"] + b["actor.bias"]) / 2)
    assert np.abs(model.arrays["actor.weight"]).min() > 0  # not the all-zero model


@pytest.mark.parametrize(
    "header, value",
    [
        ("X-Experience", "inf"),
        ("X-Experience", "-inf"),
        ("X-Experience", "nan"),
        ("X-Experience", "0"),
        ("X-Experience", "-3"),
        ("X-Experience", "2e9"),  # above max_experience (1e9)
        ("X-Experience", "lots"),
        ("X-Base-Version", "99999999999999999999"),
        ("X-Base-Version", "-1"),
        ("X-Round", "99999999999999999999"),
    ],
)
def test_numbers_from_a_client_out_of_range_are_bad_requests(
    serve: ServerFactory, header: str, value: str
) -> None:
    server = serve(clients=1)
    body = encode(nudged(small_model(), 0.01))
    headers = upload_headers(body)
    headers[header] = value

    resp = httpx.post(f"{server.url}/v1/updates", content=body, headers=headers)

    assert (resp.status_code, resp.json()["error"]) == (400, "bad_request"), resp.text
    assert header.lower() in resp.json()["detail"].lower()
    assert status(server.url)["accepted"] == 0


def test_huge_round_and_version_numbers_are_bad_requests_not_server_errors(
    serve: ServerFactory,
) -> None:
    server = serve(clients=1)

    answers = [
        httpx.get(f"{server.url}/v1/rounds/99999999999999999999"),
        httpx.get(f"{server.url}/v1/model", params={"version": "99999999999999999999"}),
    ]

    for resp in answers:
        assert (resp.status_code, resp.json()["error"]) == (400, "bad_request"), resp.text


# -- item 2: memory a client cannot multiply ----------------------------------------------


def test_a_burst_of_inflating_uploads_leaves_the_servers_memory_where_it_was(
    serve: ServerFactory,
) -> None:
    server = serve(clients=3)
    assert server.proc is not None
    pid = server.proc.pid
    bomb = f16z_bomb()
    assert len(bomb) < 2048  # inflates to 15.6 MB
    idle = memory_kib(pid, "VmRSS")
    reset = reset_peak_memory(pid)
    answers: list[int] = []

    def send(i: int) -> None:
        with httpx.Client(timeout=30) as http:
            resp = http.post(
                f"{server.url}/v1/updates",
                content=bomb,
                headers=upload_headers(
                    bomb, client=f"uav{i % 3 + 1}", key=f"b{i}", media=MEDIA_TYPES["f16z"]
                ),
            )
        answers.append(resp.status_code)

    for _ in range(2):
        threads = [threading.Thread(target=send, args=(i,)) for i in range(40)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)

    peak = memory_kib(pid, "VmHWM") if reset else memory_kib(pid, "VmRSS")
    # The code before the issue widened each to 31 MB of float32 before the shape check.
    assert (peak - idle) < 40 * 1024, f"peak {peak} KiB against idle {idle} KiB"
    assert len(answers) == 80 and all(400 <= s < 500 for s in answers), answers
    assert 413 in answers  # refused from the frame header, nothing inflated
    st = status(server.url)
    assert st["accepted"] == 0 and st["version"] == 0


def test_a_body_larger_than_the_model_could_be_is_refused_before_it_is_read(
    serve: ServerFactory,
) -> None:
    server = serve(clients=1)  # max_body_bytes 16 MiB, but the model is 34 floats
    body = b"\x00" * (1 << 20)

    resp = post(server.url, body)

    assert (resp.status_code, resp.json()["error"]) == (413, "too_large")


# -- item 3: a body-read timeout, per-client limits, a dropped client is one line ---------


def test_a_body_held_open_is_answered_408_and_closed(serve: ServerFactory) -> None:
    server = serve(clients=1, overrides=["federation.server.body_timeout_s=0.5"])
    body = encode(nudged(small_model(), 0.01))
    sock = partial_upload(server.url, upload_headers(body), len(body), body[:10])

    t0 = time.monotonic()
    answer = read_answer(sock, timeout=5.0)
    waited = time.monotonic() - t0
    sock.close()

    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b'"body_timeout"' in answer
    assert waited < 3.0  # answered, and the connection closed (read_answer saw the end)
    assert status(server.url)["refused"] == {"body_timeout": 1}


def test_one_client_cannot_hold_more_than_its_uploads_in_progress(serve: ServerFactory) -> None:
    server = serve(
        clients=2,
        overrides=[
            "federation.server.max_uploads_per_client=1",
            "federation.server.body_timeout_s=3",
        ],
    )
    body = encode(nudged(small_model(), 0.01))
    held = partial_upload(server.url, upload_headers(body, key="held"), len(body), body[:10])
    time.sleep(0.3)

    second = post(server.url, body, key="second")
    other = post(server.url, body, client="uav2", key="other")
    held.close()

    assert (second.status_code, second.json()["error"]) == (429, "too_many_uploads")
    assert second.headers["retry-after"] == "1"
    assert other.status_code == 202


def test_a_body_held_open_does_not_hold_up_another_clients_upload(serve: ServerFactory) -> None:
    server = serve(clients=2, overrides=["federation.server.body_timeout_s=2.0"])
    body = encode(nudged(small_model(), 0.01))
    held = [
        partial_upload(server.url, upload_headers(body, key=f"held{i}"), len(body), body[:10])
        for i in range(2)
    ]
    time.sleep(0.2)

    t0 = time.monotonic()
    other = post(server.url, body, client="uav2", key="other")
    elapsed = time.monotonic() - t0
    for sock in held:
        sock.close()

    assert other.status_code == 202 and elapsed < 1.0


def test_uploads_beyond_the_slots_wait_for_one_and_then_succeed(serve: ServerFactory) -> None:
    server = serve(
        clients=2,
        overrides=[
            "federation.server.max_uploads_in_flight=1",
            "federation.server.body_timeout_s=1.0",
        ],
    )
    body = encode(nudged(small_model(), 0.01))
    held = partial_upload(server.url, upload_headers(body, key="held"), len(body), body[:10])
    time.sleep(0.2)

    t0 = time.monotonic()
    waited = post(server.url, body, client="uav2", key="waits")
    elapsed = time.monotonic() - t0
    answer = read_answer(held, timeout=3.0)
    held.close()

    assert waited.status_code == 202
    assert elapsed > 0.5  # it had to wait for the held upload's slot (its 1 s timeout)
    assert answer.startswith(b"HTTP/1.1 408")


def test_a_client_told_to_retry_after_gets_through(serve: ServerFactory) -> None:
    server = serve(clients=1, overrides=["federation.server.max_uploads_per_client=1"])
    body = encode(nudged(small_model(), 0.01))
    held = partial_upload(server.url, upload_headers(body, key="held"), len(body), body[:10])
    threading.Timer(0.5, held.close).start()
    client = FedClient(server.url, "uav1", retry=RetryPolicy(attempts=5, backoff_s=0.01))

    t0 = time.monotonic()
    receipt = client.upload(nudged(small_model(), 0.01), base_version=0, experience=1.0, round_id=0)

    assert receipt.status == "accepted"
    assert time.monotonic() - t0 >= 0.9  # it waited the Retry-After, not its 10 ms backoff
    assert status(server.url)["refused"] == {"client_disconnected": 1, "too_many_uploads": 1}


def test_a_client_dropping_mid_body_is_one_log_line(serve: ServerFactory) -> None:
    server = serve(clients=1)
    body = encode(nudged(small_model(), 0.01))
    before = server.log_path.read_text() if server.log_path.exists() else ""

    sock = partial_upload(server.url, upload_headers(body), len(body), body[:20])
    time.sleep(0.2)
    sock.close()
    deadline = time.monotonic() + 5
    while status(server.url)["refused"] != {"client_disconnected": 1}:
        assert time.monotonic() < deadline, status(server.url)
        time.sleep(0.05)

    lines = server.log_path.read_text()[len(before) :].splitlines()
    dropped = [line for line in lines if "dropped" in line]
    assert len(dropped) == 1 and "uav1" in dropped[0], lines
    assert not [line for line in lines if "Traceback" in line or "ERROR" in line], lines


# -- items 2, 4, 5: the hostile set: all refused, all counted, answers as documented ------


def hostile_uploads(model: dict[str, np.ndarray]) -> list[tuple[str, bytes, dict[str, str]]]:
    """(what, body, header overrides) of uploads that must all be refused."""
    good = nudged(model, 0.01)
    f16z = MEDIA_TYPES["f16z"]
    header = safetensors.numpy.save({k: v for k, v in good.items()})
    n_header = int.from_bytes(header[:8], "little")
    lying = json.loads(header[8 : 8 + n_header])
    lying["actor.bias"]["shape"] = [2, 2]
    wrong_header = json.dumps(lying).encode()
    cases: list[tuple[str, bytes, dict[str, str]]] = [
        ("f16z bomb, one huge tensor", f16z_bomb(), {"media": f16z}),
        ("f16z bomb, a model's name", f16z_bomb("actor.bias"), {"media": f16z}),
        (
            "f16z of zeros",
            zstandard.ZstdCompressor(level=19).compress(b"\0" * (64 << 20)),
            {"media": f16z},
        ),
        ("f16z of float32", zstandard.ZstdCompressor().compress(header), {"media": f16z}),
        (
            "f16z and trailing data",
            zstandard.ZstdCompressor().compress(
                zstandard.ZstdDecompressor().decompress(encode_wire(good, "f16z")) + b"\0" * 100_000
            ),
            {"media": f16z},
        ),
        ("f16z as f32", encode_wire(good, "f16z"), {}),
        ("f32 as f16z", encode(good), {"media": f16z}),
        ("not a model", b"\x00" * 100, {}),
        ("a header of 2^60 bytes", (1 << 60).to_bytes(8, "little") + b"{}", {}),
        (
            "a shape that lies",
            len(wrong_header).to_bytes(8, "little") + wrong_header + header[8 + n_header :],
            {},
        ),
        ("wrong shapes", encode({**good, "actor.bias": np.zeros(5, np.float32)}), {}),
        ("float64", encode({k: v.astype(np.float64) for k, v in good.items()}), {}),
        ("int32", safetensors.numpy.save({**good, "actor.bias": np.zeros(4, np.int32)}), {}),
        ("an extra tensor", encode({**good, "extra": np.zeros(1, np.float32)}), {}),
        ("a missing tensor", encode({k: v for k, v in good.items() if k != "actor.bias"}), {}),
        ("NaN", encode({**good, "actor.bias": np.full(4, np.nan, np.float32)}), {}),
        ("inf", encode({**good, "actor.bias": np.full(4, np.inf, np.float32)}), {}),
        ("far from the base", encode(nudged(model, 1000.0)), {}),
        ("experience 1e308", encode(good), {"experience": "1e308"}),
        ("experience inf", encode(good), {"experience": "inf"}),
        ("experience nan", encode(good), {"experience": "nan"}),
        ("experience 0", encode(good), {"experience": "0"}),
        ("unknown base", encode(good), {"base": "7"}),
        ("a future round", encode(good), {"round_id": "5"}),
        ("unregistered client", encode(good), {"client": "uav99"}),
        ("pickle", b"\x80\x04K\x01.", {"media": "application/python-pickle"}),
        ("empty body", b"", {}),
    ]
    return cases


def test_the_hostile_set_is_refused_counted_and_leaves_the_model_intact(
    serve: ServerFactory,
) -> None:
    server = serve(clients=3)
    before = status(server.url)
    answers: dict[str, tuple[int, str]] = {}

    for i, (what, body, overrides) in enumerate(hostile_uploads(small_model())):
        kw: dict[str, object] = {"key": f"hostile-{i}", **overrides}
        resp = post(server.url, body, **kw)
        answers[what] = (resp.status_code, resp.json().get("error", ""))
    checksum_lie = httpx.post(
        f"{server.url}/v1/updates",
        content=encode(small_model()),
        headers={**upload_headers(b"other"), "Idempotency-Key": "lie"},
    )
    answers["checksum of another body"] = (checksum_lie.status_code, checksum_lie.json()["error"])

    refused_as = {what: code for what, (status_code, code) in answers.items()}
    for what, (status_code, code) in answers.items():
        assert code in REFUSALS and REFUSALS[code][0] == status_code, (what, status_code, code)
    assert refused_as["f16z bomb, one huge tensor"] == "too_large"
    assert refused_as["f16z of zeros"] == "too_large"
    assert refused_as["f16z and trailing data"] == "too_large"
    assert refused_as["experience inf"] == "bad_request"
    assert refused_as["a shape that lies"] == "incompatible_update"
    assert refused_as["wrong shapes"] == "incompatible_update"
    assert refused_as["far from the base"] == "update_out_of_bounds"
    after = status(server.url)
    assert after["accepted"] == 0 and after["version"] == 0
    assert after["checksum"] == before["checksum"]
    assert after["rejected"] == len(answers)
    by_code: dict[str, int] = {}
    for _, code in answers.values():
        by_code[code] = by_code.get(code, 0) + 1
    assert after["refused"] == by_code


# -- item 4: counters of every refusal, surviving restarts, and /metrics ------------------


def test_every_refusal_is_counted_by_reason_and_survives_kill_9(
    serve: ServerFactory, tokens_file: Path
) -> None:
    server = serve(tokens=tokens_file)
    body = encode(nudged(small_model(), 0.01))
    post(server.url, body, tok=None)  # 401
    post(server.url, body, tok=token(2))  # 403 forbidden
    post(server.url, body, tok=token(1), media="text/plain")  # 415
    post(server.url, b"\x80" * (1 << 20), tok=token(1))  # 413
    post(server.url, b"\x00" * 100, tok=token(1), key="m")  # 400 malformed
    httpx.get(f"{server.url}/v1/nothing-here")  # 404 not_found
    post(server.url, body, tok=token(1), key="ok")  # accepted
    post(server.url, body, tok=token(1), key="ok")  # duplicate
    expected = {
        "unauthorized": 1,
        "forbidden": 1,
        "unsupported_format": 1,
        "too_large": 1,
        "malformed_weights": 1,
        "not_found": 1,
    }
    st = status(server.url, token(1))
    assert st["refused"] == expected and st["rejected"] == 6
    assert (st["accepted"], st["duplicates"]) == (1, 1)

    server.kill()
    again = serve(tokens=tokens_file, init_model=None)

    st = status(again.url, token(1))
    assert st["refused"] == expected and (st["accepted"], st["duplicates"]) == (1, 1)


def test_metrics_are_prometheus_text_with_every_reason(serve: ServerFactory) -> None:
    from prometheus_client.parser import text_string_to_metric_families

    server = serve(clients=1)
    post(server.url, b"\x00" * 100, key="m")
    post(server.url, encode(nudged(small_model(), 0.01)), key="ok")

    resp = httpx.get(f"{server.url}/metrics")

    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(resp.text)
        for s in family.samples
    }
    assert samples[("fedserver_uploads_accepted_total", ())] == 1
    assert samples[("fedserver_model_version", ())] == 1
    refusal = (("reason", "malformed_weights"), ("status", "400"))
    assert samples[("fedserver_refusals_total", refusal)] == 1
    reasons = {dict(k[1])["reason"] for k in samples if k[0] == "fedserver_refusals_total"}
    assert reasons == set(REFUSALS) | {"client_disconnected"}


# -- item 5: answers as documented, unknown paths included; docs that work offline --------


def test_unknown_paths_and_methods_answer_in_the_documented_shape(serve: ServerFactory) -> None:
    server = serve(clients=1)

    missing = httpx.get(f"{server.url}/v1/nope")
    wrong = httpx.delete(f"{server.url}/v1/health")

    assert (missing.status_code, missing.json()["error"]) == (404, "not_found")
    assert "/v1/nope" in missing.json()["detail"]
    assert (wrong.status_code, wrong.json()["error"]) == (405, "method_not_allowed")


def test_the_interactive_docs_load_without_a_network(serve: ServerFactory) -> None:
    server = serve(clients=1)

    for page in ("/docs", "/redoc"):
        html = httpx.get(f"{server.url}{page}").text
        assets = [
            part.split('"')[1]
            for part in html.replace("'", '"').split(" ")
            if part.startswith(("src=", "href="))
        ]

        assert assets, html
        for asset in assets:
            assert asset.startswith("/"), f"{page} loads {asset} from elsewhere"
            got = httpx.get(f"{server.url}{asset}")
            assert got.status_code == 200 and len(got.content) > 1000, asset
    bundle = httpx.get(f"{server.url}/docs").text
    script = next(a for a in bundle.split('"') if a.endswith("swagger-ui-bundle.js"))
    assert "SwaggerUIBundle" in httpx.get(f"{server.url}{script}").text
