"""The HTTP API (FastAPI): thin over the store. One router per resource (routes_scenes.py,
routes_jobs.py, routes_workers.py), typed request models that reject unknown fields, and
errors as one line naming the field:
``{"detail": "resolution: 16384x16384 at 64 spp is 17179869184 samples a frame, ..."}``.

OpenAPI is served at /openapi.json (and /docs), Prometheus metrics at /metrics, the web
dashboard at / (static files from service/dashboard/ that use only the /v1 API). When the
settings carry a token, every /v1 route and /metrics require ``Authorization: Bearer
<token>``; /healthz and the dashboard's static files never do.
"""
from __future__ import annotations

import hmac
from pathlib import Path

from fastapi import Depends, FastAPI, HTTPException
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from warpshade import __version__

from . import metrics, routes_jobs, routes_scenes, routes_workers
from .errors import Conflict, InvalidRequest, NotFound
from .routes_jobs import format_log  # noqa: F401 - public: the text of a frame's log
from .settings import ServiceSettings
from .store import JobStore, open_store

DASHBOARD = Path(__file__).with_name("dashboard")
# The dashboard runs only its own script and styles, talks only to this server, and shows
# previews from object URLs (fetched with the token); nothing may frame it.
DASHBOARD_POLICY = ("default-src 'self'; img-src 'self' blob:; object-src 'none'; "
                    "base-uri 'none'; frame-ancestors 'none'")


class Health(BaseModel):
    ok: bool
    version: str


# -- the app --------------------------------------------------------------------------------

def create_app(settings: ServiceSettings, store: JobStore | None = None,
               on_queued=None) -> FastAPI:
    """The API over `store` (by default the one in `settings.data_dir`). `on_queued(job_id)`
    is called after a request queued frames of a job (submit, retry, resume)."""
    settings.scenes_dir.mkdir(parents=True, exist_ok=True)
    settings.outputs_dir.mkdir(parents=True, exist_ok=True)
    store = store or open_store(settings)
    app = FastAPI(title="warpshade", version=__version__,
                  description="Render USD stages to EXR frames: submit jobs, watch them, fetch "
                              "the frames.")
    app.state.settings, app.state.store = settings, store
    _install_error_handlers(app)
    app.add_middleware(BodyLimit, limit=settings.max_json_bytes, streamed=("/v1/scenes",))
    auth = [Depends(_token_check(settings.token))]
    app.include_router(routes_scenes.router(settings, store), prefix="/v1", dependencies=auth)
    app.include_router(routes_jobs.router(settings, store, on_queued or (lambda job_id: None)),
                       prefix="/v1", dependencies=auth)
    app.include_router(routes_workers.router(settings, store), prefix="/v1", dependencies=auth)

    @app.get("/metrics", response_class=PlainTextResponse, tags=["health"],
             dependencies=auth, responses={200: {"content": {"text/plain": {}}}})
    def metrics_route():
        """Prometheus metrics (text format 0.0.4): queue depth, frames by state, render
        seconds histogram, rays per second, workers alive. Needs the token when one is set."""
        return PlainTextResponse(metrics.render(store, settings.lease_ttl),
                                 media_type="text/plain; version=0.0.4; charset=utf-8")

    @app.get("/healthz", response_model=Health, tags=["health"])
    def healthz() -> Health:
        store.frame_counts([])  # the store answers
        return Health(ok=True, version=__version__)

    @app.get("/", response_class=FileResponse, include_in_schema=False)
    def dashboard():
        """The web dashboard (service/dashboard/index.html)."""
        return FileResponse(DASHBOARD / "index.html", media_type="text/html", headers={
            "Content-Security-Policy": DASHBOARD_POLICY, "Cache-Control": "no-cache"})

    app.mount("/dashboard", StaticFiles(directory=DASHBOARD), name="dashboard")
    return app


class BodyLimit:
    """Refuse a request body over `limit` bytes with a 413 naming the limit, before any route
    reads it: the body is read here (at most `limit` + 1 bytes) and handed on. Paths in
    `streamed` (uploads, which bound their own stream) pass untouched."""

    def __init__(self, app, limit: int, streamed: tuple[str, ...] = ()):
        self.app, self.limit, self.streamed = app, limit, streamed

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] in self.streamed:
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or ()).get(b"content-length", b"")
        too_big = declared.isdigit() and int(declared) > self.limit
        chunks, size = [], 0
        while not too_big:
            message = await receive()
            if message["type"] != "http.request":
                chunks.append(message)
                break
            size += len(message.get("body", b""))
            too_big = size > self.limit
            chunks.append(message)
            if not message.get("more_body", False):
                break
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


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def invalid(_request, error: RequestValidationError):
        problems = []
        status = 422
        for item in error.errors():
            loc = [str(p) for p in item.get("loc", ())]
            kind = item.get("type", "")
            if kind == "json_invalid":
                status = 400
                problems.append(("body", f"malformed JSON ({item.get('ctx', {}).get('error', item['msg'])}"
                                         f" at position {loc[-1] if len(loc) > 1 else '?'})"))
                continue
            where = loc[1:] if loc and loc[0] in ("body", "query", "path", "header") else loc
            field = ".".join(where) if where else (loc[0] if loc else "body")
            message = "unknown field" if kind == "extra_forbidden" else item["msg"]
            if kind == "model_attributes_type":
                field, message = "body", "must be a JSON object"
            problems.append((field, message))
        first = problems[0] if problems else ("body", "invalid request")
        return JSONResponse(status_code=status, content={
            "detail": f"{first[0]}: {first[1]}",
            "errors": [{"field": f, "message": m} for f, m in problems]})

    @app.exception_handler(InvalidRequest)
    async def invalid_field(_request, error: InvalidRequest):
        return JSONResponse(status_code=422, content={
            "detail": str(error), "errors": [{"field": error.field, "message": error.reason}]})

    @app.exception_handler(NotFound)
    async def not_found(_request, error: NotFound):
        return JSONResponse(status_code=404, content={"detail": str(error)})

    @app.exception_handler(Conflict)
    async def conflict(_request, error: Conflict):
        return JSONResponse(status_code=409, content={"detail": str(error)})
