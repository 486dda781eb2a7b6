"""The HTTP API (FastAPI): thin over the store. One router per resource (routes_scenes.py,
routes_jobs.py, routes_workers.py), typed request models that reject unknown fields, and
errors as one line naming the field:
``{"detail": "resolution: 16384x16384 at 64 spp is 17179869184 samples a frame, ..."}``.

OpenAPI is served at /openapi.json (no /docs: no page of scripts from elsewhere), declaring
every error it answers (api_errors.py), Prometheus metrics at /metrics, the web dashboard at
/ (static files from service/dashboard/ that use only the /v1 API), and /healthz, which
checks the job store (200, or 503 saying what is wrong). When the settings carry a token,
every /v1 route and /metrics require ``Authorization: Bearer <token>``; /healthz and the
dashboard's static files never do. Without one, only loopback hosts and the service's own
pages are answered (same_origin.py).
"""
from __future__ import annotations

import asyncio
import hmac
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from warpshade import __version__

from . import api_errors, metrics, routes_jobs, routes_scenes, routes_workers
from .api_errors import EVERY_ROUTE, RETRY_AFTER, BodyTimeout, error_response
from .routes_jobs import format_log  # noqa: F401 - public: the text of a frame's log
from .same_origin import SameOrigin
from .settings import ServiceSettings
from .store import JobStore, open_store, store_unavailable

DASHBOARD = Path(__file__).with_name("dashboard")
# The dashboard runs only its own script and styles, talks only to this server, and shows
# previews from object URLs (fetched with the token); nothing may frame it.
DASHBOARD_POLICY = ("default-src 'self'; img-src 'self' blob:; object-src 'none'; "
                    "base-uri 'none'; frame-ancestors 'none'")


class Health(BaseModel):
    ok: bool
    version: str
    detail: str | None = Field(None, description="what is wrong with the job store (503)")


# -- the app --------------------------------------------------------------------------------

def create_app(settings: ServiceSettings, store: JobStore | None = None,
               on_queued=None) -> FastAPI:
    """The API over `store` (by default the one in `settings.data_dir`). `on_queued(job_id)`
    is called after a request queued frames of a job (submit, retry, resume)."""
    settings.scenes_dir.mkdir(parents=True, exist_ok=True)
    settings.outputs_dir.mkdir(parents=True, exist_ok=True)
    store = store or open_store(settings)
    app = FastAPI(title="warpshade", version=__version__, docs_url=None, redoc_url=None,
                  description="Render USD stages to EXR frames: submit jobs, watch them, fetch "
                              "the frames.")
    app.state.settings, app.state.store = settings, store
    api_errors.install(app)
    app.add_middleware(BodyLimit, limit=settings.max_json_bytes, timeout=settings.body_timeout,
                       streamed=("/v1/scenes",))
    if settings.token is None:  # outermost: refused before any body is read
        app.add_middleware(SameOrigin)
    auth = [Depends(_token_check(settings.token))]
    for routes in (routes_scenes.router(settings, store),
                   routes_jobs.router(settings, store, on_queued or (lambda job_id: None)),
                   routes_workers.router(settings, store)):
        app.include_router(routes, prefix="/v1", dependencies=auth, responses=EVERY_ROUTE)

    @app.get("/metrics", response_class=PlainTextResponse, tags=["health"],
             dependencies=auth, responses={200: {"content": {"text/plain": {}}}, **{
                 s: EVERY_ROUTE[s] for s in (401, 403, 503)}})
    def metrics_route():
        """Prometheus metrics (text format 0.0.4): queue depth, frames by state, render
        seconds histogram, rays per second, workers alive. Needs the token when one is set."""
        return PlainTextResponse(metrics.render(store, settings.lease_ttl),
                                 media_type="text/plain; version=0.0.4; charset=utf-8")

    @app.get("/healthz", response_model=Health, response_model_exclude_none=True,
             tags=["health"], responses={
        403: EVERY_ROUTE[403], 503: {"model": Health, "description": "the job store cannot "
                                                                     "serve"}})
    def healthz():
        """200 when the job store answers, is migrated, and (SQLite) is the file serve
        opened and passes its quick_check; else 503 saying why."""
        try:
            store.check_health()
        except Exception as error:  # noqa: BLE001 - classified; anything else is raised
            reason = store_unavailable(error)
            if reason is None:
                raise
            return JSONResponse(status_code=503, headers={"Retry-After": str(RETRY_AFTER)},
                                content=Health(ok=False, version=__version__,
                                               detail=f"job store: {reason}").model_dump())
        return Health(ok=True, version=__version__)

    @app.get("/", response_class=FileResponse, include_in_schema=False)
    def dashboard():
        """The web dashboard (service/dashboard/index.html)."""
        return FileResponse(DASHBOARD / "index.html", media_type="text/html", headers={
            "Content-Security-Policy": DASHBOARD_POLICY, "Cache-Control": "no-cache"})

    app.mount("/dashboard", StaticFiles(directory=DASHBOARD), name="dashboard")
    return app


class BodyLimit:
    """Bound every request body before any route reads it:

    - a body over `limit` bytes is refused with a 413 naming the limit: the body is read here
      (at most `limit` + 1 bytes) and handed on; paths in `streamed` (uploads, which bound
      their own stream) pass untouched;
    - a ``Content-Encoding`` other than identity is a 415 (bodies are never decompressed);
    - a body whose next bytes do not come within `timeout` seconds (a Content-Length larger
      than what is sent, a stalled upload) is a 408 saying how much came."""

    def __init__(self, app, limit: int, timeout: float, streamed: tuple[str, ...] = ()):
        self.app, self.limit, self.timeout, self.streamed = app, limit, timeout, streamed

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or ())
        encoding = headers.get(b"content-encoding", b"identity").decode("latin-1")
        if encoding.strip().lower() not in ("", "identity"):
            return await error_response(415, f"Content-Encoding: {encoding!r}: this service "
                                             "takes bodies uncompressed only")(
                scope, receive, send)
        declared = headers.get(b"content-length", b"")
        received = {"bytes": 0, "done": False}

        async def in_time():
            """The next body message within the timeout (afterwards: as it comes, e.g. a
            disconnect while a response streams)."""
            if received["done"]:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.timeout)
            except asyncio.TimeoutError:
                raise BodyTimeout(self.timeout, received["bytes"], declared.decode("latin-1"))
            if message["type"] == "http.request":
                received["bytes"] += len(message.get("body", b""))
                received["done"] = not message.get("more_body", False)
            return message

        if scope["path"] in self.streamed:
            return await self.app(scope, in_time, send)
        too_big = declared.isdigit() and int(declared) > self.limit
        chunks = []
        try:
            while not too_big:
                message = await in_time()
                chunks.append(message)
                too_big = received["bytes"] > self.limit
                if message["type"] != "http.request" or received["done"]:
                    break
        except BodyTimeout as error:
            return await error.response()(scope, receive, send)
        if too_big:
            response = JSONResponse(status_code=413, content={
                "detail": f"body: more than this service's limit of {self.limit} bytes "
                          "(max_json_bytes)"})
            return await response(scope, receive, send)

        async def replay():
            return chunks.pop(0) if chunks else await receive()

        return await self.app(scope, replay, send)


def _token_check(token: str | None):
    bearer = HTTPBearer(auto_error=False, description="WARPSHADE_TOKEN")

    def check(credentials: HTTPAuthorizationCredentials | None = Depends(bearer)):
        if token is None:
            return
        if credentials is None:
            raise HTTPException(401, "Authorization: a bearer token is required "
                                     "(Authorization: Bearer $WARPSHADE_TOKEN)",
                                headers={"WWW-Authenticate": "Bearer"})
        if not hmac.compare_digest(credentials.credentials.encode(), token.encode()):
            raise HTTPException(401, "Authorization: wrong bearer token",
                                headers={"WWW-Authenticate": "Bearer"})

    return check
