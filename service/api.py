"""The HTTP API (FastAPI): thin over the store. One router per resource (scenes, jobs,
workers), typed request models that reject unknown fields, and errors as one line naming the
field: ``{"detail": "resolution: 100000x100000 is outside 1..16384 pixels a side"}``.

OpenAPI is served at /openapi.json (and /docs), Prometheus metrics at /metrics, the web
dashboard at / (static files from service/dashboard/ that use only the /v1 API). When the
settings carry a token, every /v1 route and /metrics require ``Authorization: Bearer
<token>``; /healthz and the dashboard's static files never do.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import tempfile
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr
from starlette.concurrency import run_in_threadpool

from warpshade import __version__, film
from warpshade.settings import LIGHT_UNITS, MAX_LIGHT_SAMPLES, MAX_SIDE, MAX_SPP

from . import jobs as jobspec
from . import metrics
from .errors import Conflict, InvalidRequest, NotFound
from .settings import ServiceSettings
from .store import ATTEMPT_STATES, FRAME_STATES, JOB_STATES, SUCCEEDED, JobStore, job_state, open_store

UPLOAD_CHUNK = 1 << 20
DASHBOARD = Path(__file__).with_name("dashboard")
# The dashboard runs only its own script and styles, talks only to this server, and shows
# previews from object URLs (fetched with the token); nothing may frame it.
DASHBOARD_POLICY = ("default-src 'self'; img-src 'self' blob:; object-src 'none'; "
                    "base-uri 'none'; frame-ancestors 'none'")


# -- request and response models ------------------------------------------------------------

class JobRequest(BaseModel):
    """A render job: one scene, a frame list, the settings every frame shares."""

    model_config = ConfigDict(extra="forbid")

    scene: StrictStr = Field(min_length=1, max_length=4096, description=(
        "an uploaded scene id (POST /v1/scenes) or a path relative to the server's "
        "--scene-root"))
    frames: StrictStr = Field("1", max_length=1000, description=(
        "USD time codes to render: N, A-B, A-BxSTEP, comma-separated (e.g. \"1-48\")"))
    resolution: Annotated[list[Annotated[StrictInt, Field(ge=1, le=MAX_SIDE)]],
                          Field(min_length=2, max_length=2)] | None = Field(
        None, description="[width, height]; default: the stage's render settings")
    spp: StrictInt = Field(1, ge=1, le=MAX_SPP, description="samples per pixel")
    camera: StrictStr | None = Field(None, min_length=1, max_length=4096,
                                     description="camera prim path")
    shadows: StrictBool = Field(False, description="every light casts shadows")
    priority: StrictInt = Field(0, ge=-1000, le=1000,
                                description="higher first; equal priorities first come first")
    seed: StrictInt = Field(0, ge=0, lt=2**31, description="sampling seed (spp > 1)")
    light_units: Literal[LIGHT_UNITS] | None = Field(  # type: ignore[valid-type]
        None, description="classic (Is, no falloff) or physical (the irradiance UsdLux lights "
                          "deliver); default: the stage's render settings, else classic")
    light_samples: StrictInt | None = Field(
        None, ge=1, le=MAX_LIGHT_SAMPLES, description=(
            "physical units: samples and shadow rays per area light; default: the stage's "
            "render settings, else 16"))
    name: StrictStr | None = Field(None, max_length=200,
                                   description="output file name; default: the scene's stem")
    output: StrictStr = Field(jobspec.DEFAULT_OUTPUT, max_length=1000, description=(
        "frame path template under DIR/outputs; fields {job}, {name}, {frame}"))
    paused: StrictBool = Field(False, description=(
        "submit on hold: no frame runs until POST /v1/jobs/{id}/resume"))


class FrameCounts(BaseModel):
    total: int
    queued: int = 0
    running: int = 0
    succeeded: int = 0
    failed: int = 0
    canceled: int = 0


class Output(BaseModel):
    frame: int
    path: str
    url: str
    size: int
    sha256: str


class FrameError(BaseModel):
    frame: int
    error: str


class JobView(BaseModel):
    id: int
    name: str
    state: Literal[JOB_STATES]  # type: ignore[valid-type]
    scene: str
    priority: int
    paused: bool
    render: dict
    frames: FrameCounts
    created_at: float
    finished_at: float | None
    outputs: list[Output] | None = None
    errors: list[FrameError] | None = None


class JobList(BaseModel):
    jobs: list[JobView]


class FrameView(BaseModel):
    frame: int
    state: Literal[FRAME_STATES]  # type: ignore[valid-type]
    attempt: int
    lost: int
    failures: int
    worker: str | None
    output: str
    size: int | None
    sha256: str | None
    error: str | None
    seconds: float | None
    progress: float | None = Field(description="rows traced / rows at the last heartbeat")
    started_at: float | None
    finished_at: float | None


class AttemptView(BaseModel):
    attempt: int
    worker: str
    state: Literal[ATTEMPT_STATES]  # type: ignore[valid-type]
    started_at: float
    finished_at: float | None
    error: str | None


class FrameDetail(FrameView):
    attempts: list[AttemptView]


class FrameList(BaseModel):
    frames: list[FrameView]


class SceneView(BaseModel):
    scene: str
    filename: str
    format: str
    size: int


class WorkerView(BaseModel):
    id: str
    pid: int
    host: str
    state: str
    job: int | None
    frame: int | None
    started_at: float
    last_heartbeat: float
    capabilities: dict = Field(description=(
        "what the worker renders with: device, threads (per render), cores, memory_bytes, "
        "warpshade, warp, usd and python versions"))
    blocked_jobs: list[int] = Field(description=(
        "jobs whose frames this worker no longer claims: its renders of them failed "
        "--block-after times"))


class WorkerList(BaseModel):
    workers: list[WorkerView]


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
    auth = [Depends(_token_check(settings.token))]
    app.include_router(_scenes_router(settings, store), prefix="/v1", dependencies=auth)
    app.include_router(_jobs_router(settings, store, on_queued or (lambda job_id: None)),
                       prefix="/v1", dependencies=auth)
    app.include_router(_workers_router(settings, store), prefix="/v1", dependencies=auth)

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


# -- scenes ---------------------------------------------------------------------------------

def _scenes_router(settings: ServiceSettings, store: JobStore) -> APIRouter:
    router = APIRouter(tags=["scenes"])

    @router.post("/scenes", status_code=201, response_model=SceneView,
                 openapi_extra={"requestBody": {"required": True, "content": {
                     "application/octet-stream": {"schema": {"type": "string",
                                                             "format": "binary"}}}}})
    async def upload_scene(request: Request, filename: Annotated[str, Query(
            min_length=1, max_length=255,
            description="the file's name; its extension (.usda, .usdc, .usdz, .usd) says "
                        "the format")]) -> SceneView:
        """Upload a USD file as the raw request body. Stored once per content
        (DIR/scenes/<sha256>.<ext>); returns its id for POST /v1/jobs."""
        fmt = Path(filename).suffix.lower().lstrip(".")
        if fmt not in jobspec.SCENE_FORMATS or "/" in filename or "\\" in filename:
            raise InvalidRequest("filename", f"{filename!r} is not a USD file name "
                                             "(.usd, .usda, .usdc, .usdz)")
        limit = settings.max_upload_bytes
        declared = request.headers.get("content-length")
        if declared and declared.isdigit() and int(declared) > limit:
            raise HTTPException(413, f"body: {declared} bytes is more than the upload limit "
                                     f"of {limit} bytes")
        digest, size, head = hashlib.sha256(), 0, b""
        fd, tmp = tempfile.mkstemp(prefix=".upload.", dir=settings.scenes_dir)
        try:
            with os.fdopen(fd, "wb") as f:
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > limit:
                        raise HTTPException(413, f"body: more than the upload limit of {limit} "
                                                 "bytes")
                    if len(head) < 16:
                        head += chunk[:16 - len(head)]
                    digest.update(chunk)
                    f.write(chunk)
                await run_in_threadpool(_flush, f)
            if size == 0:
                raise InvalidRequest("body", "is empty: send the USD file as the request body")
            magics = jobspec.SCENE_FORMATS[fmt]
            if not any(head.startswith(m) for m in magics):
                raise InvalidRequest("body", f"is not a .{fmt} file (it does not start with "
                                             f"{' or '.join(repr(m.decode()) for m in magics)})")
            scene_id = digest.hexdigest()
            os.replace(tmp, settings.scenes_dir / f"{scene_id}.{fmt}")
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        await run_in_threadpool(store.add_scene, scene_id, filename, fmt, size)
        return SceneView(scene=scene_id, filename=filename, format=fmt, size=size)

    return router


def _flush(f) -> None:
    f.flush()
    os.fsync(f.fileno())


def uploaded_scene(settings: ServiceSettings, store: JobStore, scene_id: str):
    """(path, uploaded file name) of an uploaded scene, or None."""
    row = store.scene(scene_id)
    if row is None:
        return None
    path = settings.scenes_dir / f"{row.id}.{row.format}"
    return (str(path), row.filename) if path.is_file() else None


# -- jobs -----------------------------------------------------------------------------------

def _jobs_router(settings: ServiceSettings, store: JobStore, on_queued) -> APIRouter:
    router = APIRouter(tags=["jobs"])

    def view(job, counts: dict, detail: bool = False) -> JobView:
        total = sum(counts.values())
        result = JobView(id=job.id, name=job.name, state=job_state(job, counts),
                         scene=job.scene, priority=job.priority, paused=job.paused,
                         render=job.render, frames=FrameCounts(total=total, **counts),
                         created_at=job.created_at, finished_at=job.finished_at)
        if detail:
            rows = store.frames_of(job.id)
            result.outputs = [Output(frame=f.frame, path=str(settings.outputs_dir / f.output),
                                     url=f"/v1/jobs/{job.id}/frames/{f.frame}/image.exr",
                                     size=f.size, sha256=f.sha256)
                              for f in rows if f.state == SUCCEEDED]
            result.errors = [FrameError(frame=f.frame, error=f.error)
                             for f in rows if f.error and f.state != SUCCEEDED]
        return result

    def job_view(job_id: int) -> JobView:
        job = store.job(job_id)
        return view(job, store.frame_counts([job_id]).get(job_id, {}), detail=True)

    @router.post("/jobs", status_code=201, response_model=JobView)
    def submit(request: JobRequest) -> JobView:
        """Queue a job: one frame task per frame, rendered by the workers."""
        spec = jobspec.make_spec(settings, **request.model_dump(),
                                 uploaded=lambda i: uploaded_scene(settings, store, i))
        job_id = store.create_job(spec)
        on_queued(job_id)
        return job_view(job_id)

    @router.get("/jobs", response_model=JobList)
    def list_jobs(state: Annotated[Literal[JOB_STATES] | None, Query()] = None,  # type: ignore
                  limit: Annotated[int, Query(ge=1)] = 100) -> JobList:
        """Jobs, newest first, with frame counts by state."""
        listed = store.list_jobs(min(limit, settings.max_jobs_listed), state)
        return JobList(jobs=[view(job, counts) for job, counts in listed])

    @router.get("/jobs/{job_id}", response_model=JobView)
    def get_job(job_id: int) -> JobView:
        """A job's state, frame counts, outputs (path, size, sha256) and frame errors."""
        return job_view(job_id)

    @router.post("/jobs/{job_id}/cancel", response_model=JobView)
    def cancel(job_id: int) -> JobView:
        """Cancel queued frames at once and running ones within one worker heartbeat."""
        store.cancel(job_id)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/pause", response_model=JobView)
    def pause(job_id: int) -> JobView:
        """Claim no more frames of the job (running frames finish)."""
        store.set_paused(job_id, True)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/resume", response_model=JobView)
    def resume(job_id: int) -> JobView:
        store.set_paused(job_id, False)
        on_queued(job_id)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/retry", response_model=JobView)
    def retry(job_id: int) -> JobView:
        """Queue failed and canceled frames again (fresh retry budgets; lifts a cancel)."""
        store.retry(job_id)
        on_queued(job_id)
        return job_view(job_id)

    @router.get("/jobs/{job_id}/frames", response_model=FrameList)
    def frames(job_id: int) -> FrameList:
        return FrameList(frames=[_frame_view(f) for f in store.frames_of(job_id)])

    @router.get("/jobs/{job_id}/frames/{frame}", response_model=FrameDetail)
    def frame(job_id: int, frame: int) -> FrameDetail:
        """One frame with every attempt (worker, outcome, times, error)."""
        row = store.frame(job_id, frame)
        return FrameDetail(**_frame_view(row).model_dump(), attempts=[
            AttemptView(attempt=a.attempt, worker=a.worker_id, state=a.state,
                        started_at=a.started_at, finished_at=a.finished_at, error=a.error)
            for a in store.attempts_of(row.id)])

    def published(job_id: int, frame: int) -> Path:
        row = store.frame(job_id, frame)
        path = settings.outputs_dir / row.output
        if row.state != SUCCEEDED or not path.is_file():
            raise NotFound(f"job {job_id}: frame {frame} has no image ({row.state})")
        return path

    @router.get("/jobs/{job_id}/frames/{frame}/image.exr", response_class=FileResponse,
                responses={200: {"content": {"image/x-exr": {}}}})
    def image(job_id: int, frame: int):
        """The frame's EXR: float32 R, G, B, A."""
        return FileResponse(published(job_id, frame), media_type="image/x-exr")

    @router.get("/jobs/{job_id}/frames/{frame}/preview.png",
                responses={200: {"content": {"image/png": {}}}})
    def preview(job_id: int, frame: int):
        """The frame tone-mapped to 8-bit sRGB."""
        rgba = film.read_exr(str(published(job_id, frame)))
        return Response(film.png_bytes(film.tone_map(rgba)), media_type="image/png")

    @router.get("/jobs/{job_id}/frames/{frame}/log", response_class=PlainTextResponse)
    def frame_log(job_id: int, frame: int):
        """Every attempt's log, oldest first."""
        row = store.frame(job_id, frame)
        return PlainTextResponse(format_log(row, store.attempts_of(row.id)))

    return router


def format_log(frame_row, attempt_rows) -> str:
    parts = []
    for a in attempt_rows:
        parts.append(f"== job {frame_row.job_id} frame {frame_row.frame} attempt {a.attempt}: "
                     f"{a.state} (worker {a.worker_id}) ==\n")
        parts.append(a.log or "")
        if a.error and a.error not in (a.log or ""):
            parts.append(f"{a.error}\n")
    if not attempt_rows:
        parts.append(f"== job {frame_row.job_id} frame {frame_row.frame}: {frame_row.state}, "
                     "no attempt yet ==\n")
    error = frame_row.error
    if error and not any(error == a.error or error in (a.log or "") for a in attempt_rows):
        # Decided outside any attempt (e.g. every live worker blocked from the job).
        if attempt_rows:
            parts.append(f"== job {frame_row.job_id} frame {frame_row.frame}: "
                         f"{frame_row.state} ==\n")
        parts.append(f"{error}\n")
    return "".join(parts)


def _frame_view(row) -> FrameView:
    return FrameView(frame=row.frame, state=row.state, attempt=row.attempt, lost=row.lost,
                     failures=row.failures, worker=row.worker_id, output=row.output,
                     size=row.size, sha256=row.sha256, error=row.error, seconds=row.seconds,
                     progress=row.progress, started_at=row.started_at, finished_at=row.finished_at)


# -- workers --------------------------------------------------------------------------------

def _workers_router(settings: ServiceSettings, store: JobStore) -> APIRouter:
    router = APIRouter(tags=["workers"])

    @router.get("/workers", response_model=WorkerList)
    def list_workers() -> WorkerList:
        """Live workers: a worker silent for longer than a lease shows as "lost"."""
        return WorkerList(workers=[WorkerView(**w)
                                   for w in store.list_workers(settings.lease_ttl)])

    return router
