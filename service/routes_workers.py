"""The API's workers: GET /v1/workers lists the live workers, their frames and capabilities."""
from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel, Field

from .settings import ServiceSettings
from .store import JobStore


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


def router(settings: ServiceSettings, store: JobStore) -> APIRouter:
    router = APIRouter(tags=["workers"])

    @router.get("/workers", response_model=WorkerList)
    def list_workers() -> WorkerList:
        """Live workers: a worker silent for longer than a lease shows as "lost"."""
        return WorkerList(workers=[WorkerView(**w)
                                   for w in store.list_workers(settings.lease_ttl)])

    return router
