"""A small HTTP client for the service (what `warpshade submit/jobs/status/...` use). Errors
become `ServiceUnavailable` carrying the server's one-line message. httpx comes with the
service extra (`pip install 'warpshade[service]'`).

A 503 (the job store did not answer: a database restart, a failover) is retried after the
server's ``Retry-After``, and so is a request that never reached the server; a request that
may have reached it (the answer was lost) is retried only when repeating it is harmless:
reads, and submits, which carry an ``Idempotency-Key`` of their own (one per `submit` call,
the same on every try), so a retry returns the job the first try created.
"""
from __future__ import annotations

import os
import time
import uuid

import httpx

from .errors import ServiceUnavailable
from .settings import DEFAULT_PORT

DEFAULT_SERVER = f"http://127.0.0.1:{DEFAULT_PORT}"
TIMEOUT = 60.0
# Tries of one request before its error is raised, and the longest wait between two (the
# waits double from BACKOFF, or are the server's Retry-After): about a minute in all.
TRIES = 8
BACKOFF = 0.5
MAX_WAIT = 15.0


def default_server() -> str:
    return os.environ.get("WARPSHADE_SERVER") or DEFAULT_SERVER


class Client:
    def __init__(self, server: str | None = None, token: str | None = None,
                 timeout: float = TIMEOUT, tries: int = TRIES):
        self.server = (server or default_server()).rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)
        self.tries = tries

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def request(self, method: str, path: str, *, repeatable: bool | None = None,
                **kwargs) -> httpx.Response:
        """Send a request, retried as the module says (`repeatable`: whether sending it twice
        is harmless; by default only for GET). Raises ServiceUnavailable."""
        repeatable = method == "GET" if repeatable is None else repeatable
        wait = BACKOFF
        for attempt in range(1, self.tries + 1):
            last = attempt == self.tries
            if hasattr(kwargs.get("content"), "seek"):
                kwargs["content"].seek(0)  # a file body is sent whole on every try
            try:
                response = self.http.request(method, path, **kwargs)
            except httpx.HTTPError as error:
                never_sent = isinstance(error, (httpx.ConnectError, httpx.ConnectTimeout))
                if not last and (never_sent or repeatable):
                    time.sleep(wait)
                    wait = min(wait * 2, MAX_WAIT)
                    continue
                raise ServiceUnavailable(f"{self.server}: {type(error).__name__}: "
                                         f"{error or 'no answer'} (is `warpshade serve` "
                                         "running? --server / WARPSHADE_SERVER)") from None
            if response.status_code == 503 and not last:
                retry_after = response.headers.get("retry-after", "")
                time.sleep(min(max(float(retry_after), wait), MAX_WAIT)
                           if retry_after.isdigit() else wait)
                wait = min(wait * 2, MAX_WAIT)
                continue
            break
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail")
            except ValueError:
                detail = None
            raise ServiceUnavailable(f"{detail or response.text.strip() or 'error'} "
                                     f"(HTTP {response.status_code})")
        return response

    def json(self, method: str, path: str, **kwargs):
        return self.request(method, path, **kwargs).json()

    def upload(self, path: str) -> str:
        """Upload a USD file; returns its scene id."""
        name = os.path.basename(path)
        with open(path, "rb") as f:
            return self.json("POST", "/v1/scenes", params={"filename": name}, repeatable=True,
                             content=f, headers={"Content-Type": "application/octet-stream"}
                             )["scene"]

    def submit(self, idempotency_key: str | None = None, **job) -> dict:
        """Submit a job once, however often the request is retried (its Idempotency-Key:
        `idempotency_key`, or a new UUID)."""
        key = idempotency_key or str(uuid.uuid4())
        return self.json("POST", "/v1/jobs", repeatable=True,
                         headers={"Idempotency-Key": key},
                         json={k: v for k, v in job.items() if v is not None})

    def job(self, job_id: int) -> dict:
        return self.json("GET", f"/v1/jobs/{job_id}")

    def jobs(self, state: str | None = None, limit: int = 100) -> list[dict]:
        params = {"limit": limit, **({"state": state} if state else {})}
        return self.json("GET", "/v1/jobs", params=params)["jobs"]

    def frames(self, job_id: int) -> list[dict]:
        return self.json("GET", f"/v1/jobs/{job_id}/frames")["frames"]

    def action(self, job_id: int, verb: str) -> dict:
        """cancel, pause, resume or retry: each leaves the job as one call would."""
        return self.json("POST", f"/v1/jobs/{job_id}/{verb}", repeatable=True, json={})

    def log(self, job_id: int, frame: int) -> str:
        return self.request("GET", f"/v1/jobs/{job_id}/frames/{frame}/log").text

    def workers(self) -> list[dict]:
        return self.json("GET", "/v1/workers")["workers"]
