"""The API's scenes: POST /v1/scenes stores an uploaded USD file once per content, under
DIR/scenes/<sha256>.<ext>, for jobs to name by its id."""
from __future__ import annotations

import errno
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from . import jobs as jobspec
from .api_errors import NO_CONTROL, UPLOAD, WRITES
from .errors import InvalidRequest
from .settings import ServiceSettings
from .store import JobStore


class SceneView(BaseModel):
    scene: str
    filename: str
    format: str
    size: int


def router(settings: ServiceSettings, store: JobStore) -> APIRouter:
    router = APIRouter(tags=["scenes"])

    @router.post("/scenes", status_code=201, response_model=SceneView,
                 responses={**UPLOAD, **WRITES}, openapi_extra={"requestBody": {
                     "required": True, "content": {
                     "application/octet-stream": {"schema": {"type": "string",
                                                             "format": "binary"}}}}})
    async def upload_scene(request: Request, filename: Annotated[str, Query(
            min_length=1, max_length=255, pattern=NO_CONTROL,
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
        chunks = request.stream()
        tmp = None
        try:
            try:
                fd, tmp = tempfile.mkstemp(prefix=".upload.", dir=settings.scenes_dir)
                with os.fdopen(fd, "wb") as f:
                    async for chunk in chunks:
                        size += len(chunk)
                        if size > limit:
                            raise HTTPException(413, "body: more than the upload limit of "
                                                     f"{limit} bytes")
                        if len(head) < 16:
                            head += chunk[:16 - len(head)]
                        digest.update(chunk)
                        f.write(chunk)
                    await run_in_threadpool(_flush, f)
            except OSError as error:
                if error.errno not in (errno.ENOSPC, errno.EDQUOT):
                    raise
                # Read the rest of the body (as far as the limit), so that the client gets
                # the answer rather than a reset connection.
                async for chunk in chunks:
                    size += len(chunk)
                    if size > limit:
                        break
                raise HTTPException(507, "body: the service's scene store is out of space "
                                         f"({error.strerror}); try again later") from None
            if size == 0:
                raise InvalidRequest("body", "is empty: send the USD file as the request body")
            magics = jobspec.SCENE_FORMATS[fmt]
            if not any(head.startswith(m) for m in magics):
                raise InvalidRequest("body", f"is not a .{fmt} file (it does not start with "
                                             f"{' or '.join(repr(m.decode()) for m in magics)})")
            scene_id = digest.hexdigest()
            os.replace(tmp, settings.scenes_dir / f"{scene_id}.{fmt}")
        except BaseException:
            if tmp is not None and os.path.exists(tmp):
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
