"""The OpenAPI description matches what the server really answers; TLS; the background
client that never blocks its caller; the command line's one-line errors."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest
from fedhelpers import ServerFactory, nudged, small_model
from openapi_core import OpenAPI
from openapi_core.datatypes import RequestParameters
from openapi_spec_validator import validate
from werkzeug.datastructures import Headers, ImmutableMultiDict

from fedserver.client import BackgroundClient, FedClient, RetryPolicy
from fedserver.codec import checksum, encode
from fedserver.wire import MEDIA_TYPES


class _Req:
    """httpx request as openapi-core's Request protocol."""

    def __init__(self, request: httpx.Request) -> None:
        url = urlparse(str(request.url))
        self.host_url = f"{url.scheme}://{url.netloc}"
        self.path = url.path
        self.method = request.method.lower()
        self.body = request.content or None
        self.content_type = request.headers.get("content-type", "")
        self.parameters = RequestParameters(
            query=ImmutableMultiDict(httpx.QueryParams(url.query).multi_items()),
            header=Headers(dict(request.headers)),
            cookie=ImmutableMultiDict(),
        )


class _Resp:
    def __init__(self, response: httpx.Response) -> None:
        self.data = response.content
        self.status_code = response.status_code
        self.content_type = response.headers.get("content-type", "")
        self.headers = Headers(dict(response.headers))


def test_real_answers_validate_against_the_served_openapi_description(
    serve: ServerFactory,
) -> None:
    server = serve(clients=2)
    spec_dict = httpx.get(f"{server.url}/openapi.json").json()
    validate(spec_dict)  # a valid OpenAPI 3.1 document
    spec_dict["servers"] = [{"url": server.url}]
    api = OpenAPI.from_dict(spec_dict)
    body = encode(nudged(small_model(), 0.01))
    upload_headers = {
        "Content-Type": MEDIA_TYPES["f32"],
        "X-Client-Id": "uav1",
        "X-Base-Version": "0",
        "X-Round": "0",
        "X-Experience": "5.0",
        "Idempotency-Key": "spec-1",
        "X-Checksum-Sha256": checksum(body),
    }
    exchanges = [
        httpx.Request("GET", f"{server.url}/v1/health"),
        httpx.Request("GET", f"{server.url}/v1/status"),
        httpx.Request("GET", f"{server.url}/v1/model", params={"format": "f16z"}),
        httpx.Request("POST", f"{server.url}/v1/updates", content=body, headers=upload_headers),
        httpx.Request("POST", f"{server.url}/v1/updates", content=body, headers=upload_headers),
        httpx.Request("GET", f"{server.url}/v1/rounds/0"),
        httpx.Request("GET", f"{server.url}/v1/rounds/99"),
        httpx.Request("POST", f"{server.url}/v1/updates", content=b"junk", headers=upload_headers),
    ]
    statuses = []
    with httpx.Client() as http:
        for request in exchanges:
            response = http.send(request)
            statuses.append(response.status_code)
            api.validate_request(_Req(request))
            api.validate_response(_Req(request), _Resp(response))

    assert statuses == [200, 200, 200, 202, 200, 200, 404, 400]


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True,
        capture_output=True,
    )  # fmt: skip
    return cert, key


def test_tls_with_a_pinned_certificate(serve: ServerFactory, tmp_path: Path) -> None:
    cert, key = _self_signed(tmp_path)
    server = serve(clients=1, tls=(cert, key))
    assert server.url.startswith("https://")

    client = FedClient(server.url, "uav1", verify=str(cert))
    receipt = client.upload(nudged(small_model(), 0.01), base_version=0, experience=1.0, round_id=0)

    assert receipt.status == "accepted"
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{server.url}/v1/health")  # an unknown certificate is refused
    plain = server.url.replace("https://", "http://")
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"{plain}/v1/health", timeout=2.0)


def test_the_background_client_never_blocks_and_picks_up_the_global_model(
    serve: ServerFactory, tmp_path: Path
) -> None:
    server = serve(clients=1)
    port = int(server.url.rsplit(":", 1)[1])
    server.kill()  # the link is down when the companion hands over its weights
    client = FedClient(
        server.url, "uav1", retry=RetryPolicy(attempts=50, backoff_s=0.1, max_backoff_s=0.2)
    )
    bg = BackgroundClient(client, poll_s=0.2)
    local = nudged(small_model(), 0.02)

    t0 = time.perf_counter()
    bg.submit(local, base_version=0, experience=10.0, round_id=0)
    handed_over_s = time.perf_counter() - t0
    assert bg.latest() is None

    serve(clients=1, ports=(port,), init_model=None)
    deadline = time.monotonic() + 20
    model = None
    while model is None or model.version < 1:
        assert time.monotonic() < deadline, bg.errors
        model = bg.latest() or model
        time.sleep(0.05)
    bg.close()

    assert handed_over_s < 0.05  # a hand-over, not a network call
    np.testing.assert_array_equal(model.arrays["actor.bias"], local["actor.bias"])
    assert bg.receipts[0].status == "accepted"
    assert client.bytes_received > 0


def _fedserver(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fedserver", *args], capture_output=True, text=True, timeout=60
    )


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    bad_tokens = tmp_path / "tokens.yaml"
    bad_tokens.write_text("uav1: short\n")
    cases = [
        (
            ["serve", "--state-dir", str(tmp_path / "s"), "--mission", "quick"],
            "give an initial model",
        ),
        (["serve", "--state-dir", str(tmp_path / "s"), "--tokens", str(bad_tokens)], "uav1: token"),
        (["serve", "--state-dir", str(tmp_path / "s"), "--mission", "nope"], "nope"),
        (
            ["serve", "--state-dir", str(tmp_path / "s"), "--init-model", str(bad_tokens)],
            "not a safetensors",
        ),
    ]
    for args, needle in cases:
        done = _fedserver(*args)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("fedserver: error:"), done.stderr
        assert needle in lines[0]


def test_tokens_command_writes_a_file_serve_accepts(tmp_path: Path) -> None:
    out = tmp_path / "tokens.yaml"
    done = _fedserver("tokens", "--clients", "4", "--out", str(out))
    assert done.returncode == 0
    from fedserver.cli import load_tokens

    tokens = load_tokens(out)
    assert list(tokens) == ["uav1", "uav2", "uav3", "uav4"]
    assert len(set(tokens.values())) == 4
    assert out.stat().st_mode & 0o077 == 0
