"""The job store: jobs → frame tasks → attempts, plus workers and uploaded scenes, in SQL
(SQLAlchemy Core), on SQLite (one file, WAL) or PostgreSQL (many machines).

Every state change is one short transaction, and every change a worker makes to its frame is
fenced by the frame's attempt number (`leases`). `JobStore` is the one object the API, the
workers and `serve`'s sweeper hold; its parts, one module each:

- `schema`: the tables as they are now; `migrations`: the numbered changes that bring an
  older database to them, applied and recorded when a store opens;
- `database`: the engine and its dialect's set-up, the two kinds of transaction, the clock;
- `locks`: the lock order every transaction keeps;
- `leases`: claim, renew, publish, fail, release (the frame's state machine, fenced);
- `sweeps`: expired leases, frames no live worker may claim, published files checked;
- `control`: scenes and jobs as the API changes them (submit, once per Idempotency-Key,
  cancel, pause, retry);
- `registry`: the worker registry; `queries`: what the API and GET /metrics read.
"""
from __future__ import annotations

from typing import Callable

import sqlalchemy as sa

from ..outputs import sha256_file
from ..settings import redact_url
from .control import Control
from .database import StoreGone, StoreUnreachable, store_unavailable, unreachable
from .leases import Claim, Leases, log_stamp, next_frame_query
from .queries import Queries, job_state
from .schema import (ATTEMPT_STATES, CANCELED, FAILED, FRAME_STATES, JOB_STATES, QUEUED,
                     RUNNING, SUCCEEDED, attempts, frames, idempotency_keys, jobs, metadata,
                     renders, scenes, worker_failures, workers)
from .sweeps import QUOTED_ERROR, Swept, Sweeps
from .registry import WorkerRegistry

__all__ = [
    "ATTEMPT_STATES", "CANCELED", "FAILED", "FRAME_STATES", "JOB_STATES", "QUEUED",
    "QUOTED_ERROR", "RUNNING", "SUCCEEDED", "Claim", "JobStore", "StoreGone", "StoreUnreachable",
    "Swept",
    "attempts", "frames", "idempotency_keys", "job_state", "jobs", "log_stamp", "metadata",
    "next_frame_query", "open_store", "renders", "scenes", "sha256_file", "store_unavailable",
    "unreachable", "worker_failures", "workers",
]


class JobStore(Leases, Sweeps, Control, WorkerRegistry, Queries):
    """The service's state behind one SQLAlchemy engine. Safe to share between threads; every
    process (API, each worker) opens its own. Opening brings the database to the current
    schema (creating it when new)."""

    def __init__(self, url: str, *, clock: Callable[[], float] | None = None,
                 max_lost: int = 3, max_retries: int = 1, block_after: int = 3,
                 idempotency_ttl: float = 86400.0):
        self.max_lost = max_lost
        self.max_retries = max_retries
        self.block_after = block_after  # 0: never block a worker
        self.idempotency_ttl = idempotency_ttl  # seconds an Idempotency-Key is remembered
        super().__init__(url, clock=clock)


def open_store(settings) -> JobStore:
    """The store a `ServiceSettings` names (creating DIR and the tables when new). Raises
    StoreUnreachable when its database cannot be reached now, WarpshadeError when it cannot
    serve (damaged, too new)."""
    from warpshade.errors import WarpshadeError

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        return JobStore(settings.db_url, max_lost=settings.max_lost,
                        max_retries=settings.max_retries, block_after=settings.block_after,
                        idempotency_ttl=settings.idempotency_ttl)
    except (sa.exc.DatabaseError, sa.exc.InterfaceError, ValueError) as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or
                  [type(error).__name__])[0]
        message = f"--db {redact_url(settings.db_url)}: cannot open the job store: {reason}"
        if unreachable(error):
            raise StoreUnreachable(message, reason) from None
        raise WarpshadeError(message) from None
