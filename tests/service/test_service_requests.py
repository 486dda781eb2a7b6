"""Hostile requests against a real `warpshade serve` on SQLite and on PostgreSQL (issue 14's
probes): malformed, oversized, compressed, stalled or smuggled requests each get a 4xx that
names the fault (service/connection.py, api.py's BodyLimit, api_errors.py), never a 500, a
reset connection or a wait without end, and the service answers the next request as before."""
from __future__ import annotations

import gzip
import json
import socket
import time

import httpx
import pytest

from service import testing
from test_service_process import Serve

JOB = {"scene": "cornell_box.usda", "resolution": [8, 8], "paused": True}
BODY = json.dumps(JOB).encode()
CHUNKED = b"%x\r\n%s\r\n0\r\n\r\n" % (len(BODY), BODY)  # BODY as one chunk
# The serve's --body-timeout (seconds): a stalled body is refused after it.
BODY_TIMEOUT = 1


@pytest.fixture(scope="module", params=testing.DATABASES)
def server(request, tmp_path_factory):
    url_of = testing.database_url(request.param)
    started = Serve(tmp_path_factory.mktemp("requests") / "data", workers=0,
                    database_url=next(url_of),
                    extra=("--max-json-bytes", "65536", "--body-timeout", str(BODY_TIMEOUT)))
    yield started
    started.stop()
    next(url_of, None)


def post(server, path="/v1/jobs", content=BODY, headers=None) -> httpx.Response:
    return httpx.post(server.url + path, content=content, timeout=30,
                      headers={"Content-Type": "application/json", **(headers or {})})


def exchange(server, raw: bytes, wait: float = 10.0) -> tuple[int, dict, float]:
    """Send `raw` on a socket of its own; (status, JSON body, seconds to the answer)."""
    host, port = server.url.removeprefix("http://").rsplit(":", 1)
    start = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=wait) as sock:
        sock.sendall(raw)
        answer = b""
        while b"\r\n\r\n" not in answer or len(answer.split(b"\r\n\r\n", 1)[1]) < int(
                dict(line.lower().split(b": ", 1) for line in answer.split(b"\r\n\r\n")[0]
                     .split(b"\r\n")[1:]).get(b"content-length", b"0")):
            chunk = sock.recv(65536)
            if not chunk:
                break
            answer += chunk
    seconds = time.monotonic() - start
    head, _, body = answer.partition(b"\r\n\r\n")
    return int(head.split(b" ")[1]), json.loads(body), seconds


def request_head(path: str, *headers: str) -> bytes:
    lines = [f"POST {path} HTTP/1.1", "Host: 127.0.0.1", *headers]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def answers_after(server) -> None:
    """The service still answers, and no request above made a job."""
    assert httpx.get(server.url + "/healthz", timeout=30).json()["ok"] is True
    assert post(server).status_code == 201
    assert len(server.client.jobs()) == 1
    httpx.post(f"{server.url}/v1/jobs/{server.client.jobs()[0]['id']}/cancel", timeout=30,
               headers={"Content-Type": "application/json"})


@pytest.mark.parametrize("name, content, detail", [
    ("nested arrays", b"[" * 30000 + b"]" * 30000, "body: JSON nested too deeply to read"),
    ("nested in a field", b'{"scene": "cornell_box.usda", "resolution": ' + b"[" * 20000
     + b"]" * 20000 + b"}", "body: JSON nested too deeply to read"),
    ("a 5000-digit number", b'{"scene": "cornell_box.usda", "seed": ' + b"9" * 5000 + b"}",
     "body: a number too long to read (Exceeds the limit (4300 digits) for integer string "
     "conversion: value has 5000 digits)"),
    ("gzip bytes without a Content-Encoding", gzip.compress(BODY),
     "body: is not UTF-8 text (JSON bodies are UTF-8; uncompressed)"),
])
def test_a_body_that_cannot_be_read_as_json_is_a_400_saying_why(server, name, content, detail):
    response = post(server, content=content)
    assert (response.status_code, response.json()["detail"]) == (400, detail), name


@pytest.mark.parametrize("path, kind", [("/v1/jobs", "application/json"),
                                        ("/v1/scenes?filename=a.usda",
                                         "application/octet-stream")])
@pytest.mark.parametrize("encoding", ["gzip", "br"])
def test_a_compressed_body_is_a_415_never_decompressed(server, path, kind, encoding):
    # 50 MB of spaces in 50 KB: never expanded.
    response = post(server, path, content=gzip.compress(b" " * (50 << 20)),
                    headers={"Content-Type": kind, "Content-Encoding": encoding})
    assert (response.status_code, response.json()["detail"]) == (
        415, f"Content-Encoding: '{encoding}': this service takes bodies uncompressed only")


@pytest.mark.parametrize("size", [40_000, 200_000, 1 << 20])
def test_an_oversized_header_is_a_431_naming_it(server, size):
    """A 1 MB Idempotency-Key (or any head over 32 KiB), however it arrives: the answer
    names the header and the limit, and the connection is not reset under the client."""
    response = post(server, headers={"Idempotency-Key": "k" * size})
    assert response.status_code == 431, response.text
    detail = response.json()["detail"]
    assert detail.startswith("headers: the request line and headers "), detail
    assert detail.lower().endswith("(the longest: idempotency-key); this service takes at "
                                   "most 32768 bytes") or detail.endswith(
        "(at the header Idempotency-Key); this service takes at most 32768 bytes"), detail


def test_an_idempotency_key_over_its_own_bound_is_a_422(server):
    response = post(server, headers={"Idempotency-Key": "k" * 8000})
    assert (response.status_code, response.json()["detail"]) == (
        422, "Idempotency-Key: String should have at most 200 characters")


@pytest.mark.parametrize("headers, detail", [
    (("Content-Length: -1",), "request: not a valid HTTP/1.1 request (bad Content-Length)"),
    (("Content-Length: 70", "Content-Length: 5"),
     "request: not a valid HTTP/1.1 request (conflicting Content-Length headers)"),
    (("Content-Length: 5", "Transfer-Encoding: chunked"),
     "request: not a valid HTTP/1.1 request (both Content-Length and Transfer-Encoding: send "
     "one or the other)"),
])
def test_a_content_length_that_lies_or_contradicts_is_a_400(server, headers, detail):
    status, body, _ = exchange(server, request_head(
        "/v1/jobs", "Content-Type: application/json", *headers) + CHUNKED)
    assert (status, body["detail"]) == (400, detail)


@pytest.mark.parametrize("path, kind", [("/v1/jobs", "application/json"),
                                        ("/v1/scenes?filename=a.usda",
                                         "application/octet-stream")])
def test_a_body_shorter_than_its_content_length_is_a_408_after_the_timeout(server, path, kind):
    """Before: the request waited for the missing bytes as long as the client kept the
    connection open."""
    sent = b"#usda 1.0\n" if "scenes" in path else BODY
    status, body, seconds = exchange(server, request_head(
        path, f"Content-Type: {kind}", "Content-Length: 5000") + sent)
    assert (status, body["detail"]) == (
        408, f"body: {len(sent)} bytes of the 5000 its Content-Length says came, then nothing "
             f"for {BODY_TIMEOUT} s")
    assert seconds < BODY_TIMEOUT + 5
    assert not [p for p in (server.data / "scenes").iterdir() if p.name.startswith(".")]


def test_after_every_probe_the_service_answers(server):
    answers_after(server)
