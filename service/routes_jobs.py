"""The API's jobs: submit (POST /v1/jobs), list, inspect, cancel, pause, resume, retry, and
each frame's state, attempts, EXR, preview and log.

A submit with an ``Idempotency-Key`` header creates its job once: a retry of the same
request under the key (after a timeout, a 503) answers 200 with the job the first created.
Path ids are bounded (job ids 1.., frames 0.., both up to 2^31 - 1, what either database
holds): beyond, a 422 naming the field.

The request model's render fields are generated from the settings table
(warpshade/settings.py, the rows a job carries), so that POST /v1/jobs takes exactly what
`warpshade submit` and `warpshade render` take, with the same defaults and bounds, and answers
a value out of bounds with a 422 naming the field.
"""
from __future__ import annotations

import errno
import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal, Optional

from fastapi import APIRouter, Header, Query
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, PlainTextResponse, Response
from pydantic import (BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt,
                      StrictStr, create_model)

from warpshade.frames import FRAMESPEC_FORMS
from warpshade.settings import JOB_SETTINGS, MAX_SIDE, SETTINGS, Setting

from . import jobs as jobspec
from .api_errors import BY_ID, CONFLICTS, NO_CONTROL, SUBMIT, WRITES
from .errors import InvalidRequest, NotFound
from .previews import preview_png
from .routes_scenes import uploaded_scene
from .settings import ServiceSettings
from .store import ATTEMPT_STATES, FRAME_STATES, JOB_STATES, SUCCEEDED, JobStore, job_state

# Longest text a request field takes (a scene path, a camera path).
MAX_TEXT = 4096
# Ids as both databases store them (32-bit INTEGER).
MAX_ID = 2 ** 31 - 1
JobId = Annotated[int, PathParam(ge=1, le=MAX_ID, description="a job's id")]
FrameNumber = Annotated[int, PathParam(ge=0, le=MAX_ID, description="a frame of the job")]
IdempotencyKey = Annotated[Optional[str], Header(
    alias="Idempotency-Key", min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$",
    description="any printable ASCII text, e.g. a UUID: a retry of the same request under "
                "the same key returns the job the first created (200) instead of "
                "another; another request under a used key is a 409")]


# -- request and response models ------------------------------------------------------------

def setting_field(row: Setting) -> tuple[object, object]:
    """The request field of one settings-table row: (annotation, Field) taking what
    RenderSettings takes, with its default and its help as the description."""
    if row.kind == "int":
        bounds = {"ge": row.low, "le": row.high}
        annotation = Annotated[StrictInt, Field(**{k: v for k, v in bounds.items()
                                                   if v is not None})]
    elif row.kind == "float":
        above = {} if row.low is None else {"gt": row.low}
        annotation = Annotated[StrictFloat, Field(allow_inf_nan=False, **above)]
    elif row.kind == "bool":
        annotation = StrictBool
    elif row.kind == "text":
        annotation = Annotated[StrictStr, Field(min_length=1, max_length=MAX_TEXT,
                                                pattern=NO_CONTROL)]
    elif row.kind == "choice":
        annotation = Literal[row.choices]
    elif row.kind == "names":
        annotation = Annotated[list[Literal[row.choices]],
                               Field(min_length=row.low or 0, max_length=len(row.choices))]
    elif row.kind == "resolution":
        annotation = Annotated[list[Annotated[StrictInt, Field(ge=1, le=MAX_SIDE)]],
                               Field(min_length=2, max_length=2)]
    else:
        raise ValueError(f"{row.name}: no request field for settings of kind {row.kind!r}")
    default = list(row.default) if isinstance(row.default, tuple) else row.default
    if default is None:
        annotation = Optional[annotation]
    return annotation, Field(default, description=row.help)


JobRequest = create_model(
    "JobRequest", __config__=ConfigDict(extra="forbid"),
    __doc__="A render job: one scene, a frame list, the settings every frame shares.",
    scene=(StrictStr, Field(min_length=1, max_length=MAX_TEXT, pattern=NO_CONTROL, description=(
        "an uploaded scene id (POST /v1/scenes) or a path relative to the server's "
        "--scene-root"))),
    frames=(StrictStr, Field("1", max_length=1000, pattern=NO_CONTROL, description=(
        f"whole frames (USD time codes) from 0, a FRAMESPEC: {FRAMESPEC_FORMS}"))),
    **{name: setting_field(SETTINGS[name]) for name in JOB_SETTINGS},
    priority=(StrictInt, Field(0, ge=-1000, le=1000, description=(
        "higher first; equal priorities first come first"))),
    name=(Optional[StrictStr], Field(None, max_length=200, pattern=NO_CONTROL, description=(
        "output file name; default: the scene's stem"))),
    output=(StrictStr, Field(jobspec.DEFAULT_OUTPUT, max_length=1000, description=(
        "frame path template under DIR/outputs: the frame as #### or $F4 (as for "
        "`warpshade render -o`) or {frame}; also {job} and {name}"))),
    paused=(StrictBool, Field(False, description=(
        "submit on hold: no frame runs until POST /v1/jobs/{id}/resume"))))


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


def router(settings: ServiceSettings, store: JobStore, on_queued) -> APIRouter:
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

    @router.post("/jobs", status_code=201, response_model=JobView, responses={
        **SUBMIT, **WRITES, 200: {"model": JobView, "description": (
            "the job this Idempotency-Key's first submit created")}})
    def submit(request: JobRequest, response: Response,
               idempotency_key: IdempotencyKey = None) -> JobView:
        """Queue a job: one frame task per frame, rendered by the workers."""
        values = request.model_dump()
        try:
            spec = jobspec.make_spec(settings, **values,
                                     uploaded=lambda i: uploaded_scene(settings, store, i))
        except OSError as error:  # the scene's path, looked up under the scene root
            if error.errno != errno.ENAMETOOLONG:
                raise
            raise InvalidRequest("scene", f"a name in the path is longer than the file "
                                          f"system takes ({error.strerror})") from None
        fingerprint = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
        job_id, created = store.submit_job(spec, idempotency_key, fingerprint)
        if created:
            on_queued(job_id)
        else:
            response.status_code = 200
        return job_view(job_id)

    @router.get("/jobs", response_model=JobList)
    def list_jobs(state: Annotated[Literal[JOB_STATES] | None, Query()] = None,  # type: ignore
                  limit: Annotated[int, Query(ge=1, le=MAX_ID)] = 100) -> JobList:
        """Jobs, newest first, with frame counts by state."""
        listed = store.list_jobs(min(limit, settings.max_jobs_listed), state)
        return JobList(jobs=[view(job, counts) for job, counts in listed])

    @router.get("/jobs/{job_id}", response_model=JobView, responses=BY_ID)
    def get_job(job_id: JobId) -> JobView:
        """A job's state, frame counts, outputs (path, size, sha256) and frame errors."""
        return job_view(job_id)

    @router.post("/jobs/{job_id}/cancel", response_model=JobView, responses={**BY_ID, **WRITES})
    def cancel(job_id: JobId) -> JobView:
        """Cancel queued frames at once and running ones within one worker heartbeat; a
        finished job (succeeded or failed) stays as it is."""
        store.cancel(job_id)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/pause", response_model=JobView,
                 responses={**BY_ID, **WRITES, **CONFLICTS})
    def pause(job_id: JobId) -> JobView:
        """Claim no more frames of the job (running frames finish)."""
        store.set_paused(job_id, True)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/resume", response_model=JobView,
                 responses={**BY_ID, **WRITES, **CONFLICTS})
    def resume(job_id: JobId) -> JobView:
        store.set_paused(job_id, False)
        on_queued(job_id)
        return job_view(job_id)

    @router.post("/jobs/{job_id}/retry", response_model=JobView, responses={**BY_ID, **WRITES})
    def retry(job_id: JobId) -> JobView:
        """Queue failed and canceled frames again (fresh retry budgets; lifts a cancel)."""
        store.retry(job_id)
        on_queued(job_id)
        return job_view(job_id)

    @router.get("/jobs/{job_id}/frames", response_model=FrameList, responses=BY_ID)
    def frames(job_id: JobId) -> FrameList:
        return FrameList(frames=[_frame_view(f) for f in store.frames_of(job_id)])

    @router.get("/jobs/{job_id}/frames/{frame}", response_model=FrameDetail, responses=BY_ID)
    def frame(job_id: JobId, frame: FrameNumber) -> FrameDetail:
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
                responses={200: {"content": {"image/x-exr": {}}}, **BY_ID})
    def image(job_id: JobId, frame: FrameNumber):
        """The frame's EXR: float32 R, G, B, A."""
        return FileResponse(published(job_id, frame), media_type="image/x-exr")

    @router.get("/jobs/{job_id}/frames/{frame}/preview.png",
                responses={200: {"content": {"image/png": {}}}, **BY_ID})
    def preview(job_id: JobId, frame: FrameNumber):
        """The frame tone-mapped to 8-bit sRGB, box-filtered down to the service's
        preview_max_side."""
        return Response(preview_png(str(published(job_id, frame)), settings.preview_max_side),
                        media_type="image/png")

    @router.get("/jobs/{job_id}/frames/{frame}/log", response_class=PlainTextResponse,
                responses=BY_ID)
    def frame_log(job_id: JobId, frame: FrameNumber):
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
