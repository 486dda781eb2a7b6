"""A small HTTP client for the service (what `warpshade submit/jobs/status/...` use). Errors
become `ServiceUnavailable` carrying the server's one-line message. httpx comes with the
service extra (`pip install 'warpshade[service]'`)."""
from __future__ import annotations

import os

import httpx

from .errors import ServiceUnavailable
from .settings import DEFAULT_PORT

DEFAULT_SERVER = f"http://127.0.0.1:{DEFAULT_PORT}"
TIMEOUT = 60.0


def default_server() -> str:
    return os.environ.get("WARPSHADE_SERVER") or DEFAULT_SERVER


class Client:
    def __init__(self, server: str | None = None, token: str | None = None,
                 timeout: float = TIMEOUT):
        self.server = (server or default_server()).rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.HTTPError as error:
            raise ServiceUnavailable(f"{self.server}: {type(error).__name__}: {error or 'no answer'}"
                                     " (is `warpshade serve` running? --server / "
                                     "WARPSHADE_SERVER)") from None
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
            return self.json("POST", "/v1/scenes", params={"filename": name},
                             content=f, headers={"Content-Type": "application/octet-stream"}
                             )["scene"]

    def submit(self, **job) -> dict:
        return self.json("POST", "/v1/jobs", json={k: v for k, v in job.items() if v is not None})

    def job(self, job_id: int) -> dict:
        return self.json("GET", f"/v1/jobs/{job_id}")

    def jobs(self, state: str | None = None, limit: int = 100) -> list[dict]:
        params = {"limit": limit, **({"state": state} if state else {})}
        return self.json("GET", "/v1/jobs", params=params)["jobs"]

    def frames(self, job_id: int) -> list[dict]:
        return self.json("GET", f"/v1/jobs/{job_id}/frames")["frames"]

    def action(self, job_id: int, verb: str) -> dict:
        return self.json("POST", f"/v1/jobs/{job_id}/{verb}")

    def log(self, job_id: int, frame: int) -> str:
        return self.request("GET", f"/v1/jobs/{job_id}/frames/{frame}/log").text

    def workers(self) -> list[dict]:
        return self.json("GET", "/v1/workers")["workers"]
