"""Acceptance of the service's guards against a real `warpshade serve` (issue 14): one serve
per --data, a store whose file is deleted, replaced or damaged answers 503 (never 500) and
/healthz says so, a PostgreSQL outage is a 503 with Retry-After and `warpshade submit` rides
it out creating its job once (Idempotency-Key), the no-token mode answers only loopback
hosts and its own pages, a token has 16 characters or more, and the listening socket has
TCP_NODELAY."""
from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
import threading
import urllib.parse

import httpx
import pytest

from service.settings import ServiceSettings
from test_service_process import Serve, database_url, serve, wait_until  # noqa: F401 - fixtures

JOB = {"scene": "cornell_box.usda", "frames": "1-2", "resolution": [8, 8], "paused": True}


def run_serve(data, *args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "warpshade.cli", "serve", "--data", str(data),
                           "--port", "0", "--workers", "0", *args], capture_output=True,
                          text=True, timeout=60, env={**os.environ, **(env or {})})


# -- one serve per data folder, a token worth its name ---------------------------------------

def test_a_second_serve_on_the_same_data_is_refused(serve, database_url):
    first = serve(workers=0)
    db = ("--db", database_url) if database_url else ()
    second = run_serve(first.data, *db)
    assert second.returncode == 1, second.stderr
    assert second.stderr.strip().splitlines()[-1] == (
        f"warpshade: error: --data {first.data}: another `warpshade serve` (pid "
        f"{first.proc.pid}) is using it; stop it first, or give this one another --data")
    assert first.client.jobs() == []  # the first goes on
    first.stop()
    again = serve(workers=0)  # the lock goes with its process
    assert again.client.jobs() == []


def test_a_token_shorter_than_16_characters_is_refused(tmp_path):
    short = run_serve(tmp_path / "d", env={"WARPSHADE_TOKEN": "let-me-in"})
    assert short.returncode == 1
    assert "token: 9 characters is too short to guess at; use at least 16" in short.stderr
    with pytest.raises(Exception, match="token: 15 characters"):
        ServiceSettings(data_dir=tmp_path, token="x" * 15)
    assert ServiceSettings(data_dir=tmp_path, token="x" * 16).token == "x" * 16


# -- the store's health ----------------------------------------------------------------------

def sqlite_only(database_url):
    if database_url is not None:
        pytest.skip("a database file is SQLite's")


@pytest.mark.parametrize("how", ["deleted", "replaced"])
def test_a_database_file_deleted_or_replaced_under_serve_stops_it_accepting_work(
        serve, database_url, how):
    sqlite_only(database_url)
    server = serve(workers=0)
    job = server.client.submit(**JOB)["id"]
    database = server.data / "jobs.sqlite"
    for suffix in ("", "-wal", "-shm"):
        if os.path.exists(f"{database}{suffix}"):
            os.unlink(f"{database}{suffix}")
    if how == "replaced":
        database.write_bytes(b"")  # an empty database where ours was
    expected = (f"job store: {database} was deleted or replaced while the service ran; "
                "nothing is accepted until `warpshade serve` is restarted on it")
    for method, path, body in (("POST", "/v1/jobs", JOB), ("GET", f"/v1/jobs/{job}", None),
                               ("POST", f"/v1/jobs/{job}/cancel", {}), ("GET", "/v1/jobs", None)):
        answer = server.client.http.request(method, path, json=body)
        assert (answer.status_code, answer.json()["detail"]) == (503, expected), answer.text
        assert answer.headers["retry-after"] == "2"
    health = server.client.http.get("/healthz")
    assert (health.status_code, health.json()["ok"], health.json()["detail"]) == (
        503, False, expected)
    assert (database.stat().st_size if database.exists() else 0) == 0  # nothing written


def damage(database, tables=("frames",)):
    """Overwrite the first page of each of `tables` and of their indexes (a failing disk)."""
    with sqlite3.connect(database) as conn:  # every page in the file itself, none in the WAL
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        page_size = conn.execute("PRAGMA page_size").fetchone()[0]
        roots = [r for r, in conn.execute(
            f"SELECT rootpage FROM sqlite_master WHERE tbl_name IN ({', '.join('?' * len(tables))})",
            tables)]
    with open(database, "r+b") as f:
        for root in roots:
            f.seek((root - 1) * page_size + 8)
            f.write(bytes(range(256)) * (page_size // 512))


def test_serve_refuses_a_damaged_database_in_one_line(serve, database_url):
    sqlite_only(database_url)
    server = serve(workers=0)
    for i in range(30):  # enough rows for pages of their own
        server.client.submit(**{**JOB, "frames": "1-40", "output": f"{i}/{{frame}}.exr"})
    server.stop()
    database = server.data / "jobs.sqlite"
    damage(database)
    refused = run_serve(server.data)
    assert refused.returncode == 1, refused.stderr
    assert refused.stderr.strip().splitlines()[-1].startswith(
        f"warpshade: error: --db sqlite:///{database}: the job store cannot serve: database "
        "disk image is malformed (quick_check: ")
    with open(database, "r+b") as f:  # the header gone
        f.write(b"\0" * 100)
    refused = run_serve(server.data)
    assert refused.returncode == 1
    assert refused.stderr.strip().splitlines()[-1] == (
        f"warpshade: error: --db sqlite:///{database}: cannot open the job store: file is not "
        "a database")


def test_a_database_damaged_under_a_running_api_is_a_503_never_a_500(tmp_path):
    from test_service_api import SCENES, LiveServer

    server = LiveServer(ServiceSettings(data_dir=tmp_path / "d", scene_root=SCENES))
    try:
        for i in range(30):
            assert server.submit(**{**JOB, "frames": "1-40", "output": f"{i}/{{frame}}.exr"}
                                 ).status_code == 201
        assert server.http.get("/healthz").json() == {"ok": True, "version": "0.1.0"}
        damage(server.settings.data_dir / "jobs.sqlite")
        server.store.engine.dispose()  # connections that read the file anew, not their cache
        health = server.http.get("/healthz")
        assert (health.status_code, health.json()["ok"]) == (503, False)
        assert health.json()["detail"].startswith(
            "job store: database disk image is malformed (quick_check: ")
        for path in ("/metrics", "/v1/jobs", "/v1/jobs/3/frames", "/v1/jobs/3/frames/1"):
            answer = server.http.get(path)
            assert (answer.status_code, answer.json()["detail"]) == (
                503, "job store: database disk image is malformed (the database file is "
                     "damaged: restore it from a backup)"), path
    finally:
        server.close()


# -- PostgreSQL going away: 503, Retry-After, a submit that rides it out ----------------------

class Proxy:
    """A TCP relay on a free loopback port to PostgreSQL; `cut()` drops every connection and
    refuses new ones (the database gone), `mend()` accepts again."""

    def __init__(self, target: tuple[str, int]):
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.open: list[socket.socket] = []
        self.lock = threading.Lock()
        self._serve()

    def _serve(self):
        threading.Thread(target=self._accept, args=(self.listener,), daemon=True).start()

    def _accept(self, listener):
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self.lock:
                self.open += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(source, sink):
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        for s in (source, sink):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self):
        self.listener.shutdown(socket.SHUT_RDWR)  # stops listening, wakes the accept
        self.listener.close()
        with self.lock:
            for s in self.open:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
            self.open.clear()

    def mend(self):
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", self.port))
        self.listener.listen(64)
        self._serve()


def test_a_lost_database_is_a_503_and_submit_retries_into_one_job(tmp_path, database_url):
    if database_url is None:
        pytest.skip("a database server to lose is PostgreSQL's")
    url = urllib.parse.urlsplit(database_url)
    proxy = Proxy((url.hostname, url.port or 5432))
    through = url._replace(netloc=url.netloc.replace(
        f"{url.hostname}:{url.port}" if url.port else url.hostname,
        f"127.0.0.1:{proxy.port}")).geturl()
    server = Serve(tmp_path / "data", workers=0, database_url=through)
    try:
        before = server.client.submit(**JOB)["id"]
        proxy.cut()
        answer = server.client.http.post("/v1/jobs", json=JOB)
        assert answer.status_code == 503, answer.text
        assert answer.headers["retry-after"] == "2"
        assert answer.json()["detail"].startswith("job store: ")
        assert server.client.http.get("/healthz").status_code == 503
        # `warpshade submit` during the outage: it waits, retries under one key, and the
        # job exists once when the database is back.
        submit = subprocess.Popen(
            [sys.executable, "-m", "warpshade.cli", "submit", "cornell_box.usda", "--frames",
             "1", "--res", "8x8", "--paused", "-q", "--server", server.url],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=server.env)
        failed = server.log().count("the job store did not answer")
        wait_until(lambda: server.log().count("the job store did not answer") > failed, 30,
                   "the submit's first try to fail")
        proxy.mend()
        out, err = submit.communicate(timeout=90)
        assert submit.returncode == 0, err
        created = int(out.strip())
        assert [j["id"] for j in server.client.jobs()] == [created, before]
        assert server.client.http.get("/healthz").json()["ok"] is True
    finally:
        if proxy.listener.fileno() == -1:
            proxy.mend()
        server.stop()


def test_an_idempotency_key_submits_its_job_once(serve):
    server = serve(workers=0)
    http = server.client.http
    first = http.post("/v1/jobs", json=JOB, headers={"Idempotency-Key": "job-of-monday"})
    again = http.post("/v1/jobs", json=JOB, headers={"Idempotency-Key": "job-of-monday"})
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json() == first.json()
    other = http.post("/v1/jobs", json={**JOB, "frames": "3"},
                      headers={"Idempotency-Key": "job-of-monday"})
    assert (other.status_code, other.json()["detail"]) == (
        409, f"Idempotency-Key: 'job-of-monday' was used for job {first.json()['id']}, "
             "submitted with another request")
    fresh = http.post("/v1/jobs", json=JOB, headers={"Idempotency-Key": "job-of-tuesday"})
    assert fresh.status_code == 201 and fresh.json()["id"] != first.json()["id"]
    # Eight clients retrying one key at once still make one job.
    threads, answers = [], []
    for _ in range(8):
        t = threading.Thread(target=lambda: answers.append(httpx.post(
            f"{server.url}/v1/jobs", json={**JOB, "frames": "5"}, timeout=60,
            headers={"Idempotency-Key": "storm"})))
        threads.append(t)
        t.start()
    for t in threads:
        t.join()
    assert sorted(a.status_code for a in answers) == [200] * 7 + [201]
    assert len({a.json()["id"] for a in answers}) == 1
    assert len(server.client.jobs()) == 3


# -- no token: loopback hosts and the service's own pages only --------------------------------

def test_without_a_token_other_pages_and_other_hosts_are_refused(serve, tmp_path):
    server = serve(workers=0)
    job = server.client.submit(**JOB)["id"]
    plain = httpx.Client(base_url=server.url, timeout=30)
    port = server.url.rsplit(":", 1)[1]
    refused = [
        # A cross-site form POST (no preflight) and a text/plain upload.
        plain.post(f"/v1/jobs/{job}/cancel", content=b"x=1",
                   headers={"Content-Type": "application/x-www-form-urlencoded"}),
        plain.post("/v1/scenes", params={"filename": "a.usda"}, content=b"#usda 1.0\n",
                   headers={"Content-Type": "text/plain"}),
        plain.post(f"/v1/jobs/{job}/cancel"),  # no body type at all
        # Another page's Origin, whatever the body type.
        plain.post(f"/v1/jobs/{job}/cancel", json={},
                   headers={"Origin": "http://evil.example"}),
        plain.post("/v1/jobs", json=JOB, headers={"Origin": "null"}),
        # DNS rebinding: a name that resolves here but is not loopback's, reads included.
        plain.get("/v1/jobs", headers={"Host": f"evil.example:{port}"}),
        plain.post("/v1/jobs", json=JOB, headers={"Host": f"evil.example:{port}",
                                                   "Origin": f"http://evil.example:{port}"}),
    ]
    assert [r.status_code for r in refused] == [415, 415, 415, 403, 403, 403, 403], [
        r.text for r in refused]
    assert refused[0].json()["detail"] == (
        "Content-Type: application/x-www-form-urlencoded is neither application/json nor "
        "application/octet-stream; without a token a request that changes anything must be "
        "one of them")
    assert refused[3].json()["detail"] == ("Origin: 'http://evil.example' is not this "
                                           "service; without a token only its own pages may "
                                           "change anything")
    assert refused[5].json()["detail"].startswith(f"Host: 'evil.example:{port}' is not this "
                                                  "machine")
    assert server.client.job(job)["state"] == "paused" and len(server.client.jobs()) == 1
    assert list((server.data / "scenes").iterdir()) == []
    # What the service's own page and the command line send is answered.
    own = plain.post(f"/v1/jobs/{job}/pause", headers={"Origin": server.url})
    assert own.status_code == 200, own.text
    for host in (f"localhost:{port}", f"127.0.0.2:{port}"):
        assert plain.get("/v1/jobs", headers={"Host": host}).status_code == 200
    assert server.cli("cancel", job).returncode == 0
    assert server.client.job(job)["state"] == "canceled"
    plain.close()


# -- TCP_NODELAY -----------------------------------------------------------------------------

def test_the_listening_socket_has_tcp_nodelay(tmp_path):
    from service.server import Service

    service = Service(ServiceSettings(data_dir=tmp_path / "d", port=0, workers=0))
    sock = service._bind()
    try:
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
    finally:
        sock.close()
        service.store.close()
        os.close(service._lock)
