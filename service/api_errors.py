"""The API's errors as the schema declares them: one `Error` body for every 4xx and 5xx the
service answers (``{"detail": "field: reason", "errors": [{"field", "message"}]}``), the
responses each kind of route declares, and the handlers that make them.

- a request that does not fit its model: 422 (400 for malformed JSON), each problem named;
- `InvalidRequest` 422, `NotFound` 404, `Conflict` 409 (service/errors.py);
- the job store unreachable, its file gone or replaced, its file corrupt: 503 with
  ``Retry-After`` (a retried submit with the same ``Idempotency-Key`` returns the job the
  first one created);
- a value the database cannot hold: 422 (a full disk on an upload is the route's 507);
- a body that cannot be read as JSON at all (nested too deeply, a number of thousands of
  digits, not UTF-8): 400 saying which; one that stops coming (`BodyTimeout`): 408; one
  compressed: 415 (api.py's BodyLimit).
"""
from __future__ import annotations

import logging

import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from .errors import Conflict, InvalidRequest, NotFound
from .store import StoreGone, store_unavailable

log = logging.getLogger("warpshade.service")
# Seconds a client waits before retrying a 503: a database restart or a failover.
RETRY_AFTER = 2
# The pattern of text fields that take no control characters (a NUL is no path and no
# PostgreSQL text), and what a 422 says of a value that has one.
NO_CONTROL = r"^[^\x00-\x1f\x7f]*$"
NO_CONTROL_MESSAGE = "holds a control character"


class ErrorItem(BaseModel):
    field: str = Field(description="the request field at fault (body, query and path "
                                   "fields by name; nested ones dotted)")
    message: str


class Error(BaseModel):
    """Every error the service answers."""

    detail: str = Field(description="one line, starting with the field at fault")
    errors: list[ErrorItem] | None = Field(None, description="each problem of a 422")


def _responses(*statuses: int) -> dict:
    return {status: {"model": Error, "description": DESCRIPTIONS[status]}
            for status in statuses}


DESCRIPTIONS = {
    400: "malformed JSON, or a body that cannot be read as JSON (nested too deeply, not "
         "UTF-8); a malformed HTTP request",
    408: "the body stopped coming (fewer bytes than its Content-Length, a stalled upload)",
    401: "the bearer token is missing or wrong (when serve has one)",
    403: "without a token: a Host that is not loopback, or an Origin that is not the service",
    404: "no such job, frame or image",
    409: "the request contradicts the job's state or another job's outputs",
    413: "the body is larger than serve's limit (max_json_bytes; an upload: --max-upload-mb)",
    415: "a compressed body (Content-Encoding), or without a token: a state-changing request "
         "that is neither JSON nor application/octet-stream",
    422: "a field out of its bounds or of the wrong type, named in detail",
    431: "the request line and headers are over the service's limit (32 KiB)",
    503: "the job store is unreachable or unhealthy; retry after Retry-After seconds",
    507: "no space left for the upload",
}
# What every /v1 route may answer, and what routes of each kind add.
EVERY_ROUTE = _responses(401, 403, 422, 431, 503)
BY_ID = _responses(404)
WRITES = _responses(408, 413, 415)  # 413: a JSON body over max_json_bytes
CONFLICTS = _responses(409)
SUBMIT = _responses(400, 409)
UPLOAD = _responses(413, 507)


def install(app: FastAPI) -> None:
    """The handlers that turn the service's exceptions into `Error` bodies, and a schema that
    says every error is JSON, whatever the route's own answer (FastAPI files the declared
    errors of a text or file route under that route's media type)."""
    plain_schema = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = plain_schema()
            for operations in schema["paths"].values():
                for operation in operations.values():
                    for status, response in operation["responses"].items():
                        content = response.get("content", {})
                        if status[0] in "45" and content and "application/json" not in content:
                            response["content"] = {"application/json": content.popitem()[1]}
        return app.openapi_schema

    app.openapi = openapi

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
            if kind == "string_pattern_mismatch" and item.get("ctx", {}).get("pattern") == NO_CONTROL:
                message = NO_CONTROL_MESSAGE
            if kind == "model_attributes_type":
                field, message = "body", "must be a JSON object"
            problems.append((field, message))
        first = problems[0] if problems else ("body", "invalid request")
        return error_response(status, f"{first[0]}: {first[1]}", problems)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, error: StarletteHTTPException):
        # FastAPI's one "There was an error parsing the body" for every reason but a JSON
        # syntax error: say which, from the exception it was raised from.
        if error.status_code == 400 and error.__cause__ is not None:
            return error_response(400, f"body: {unreadable(error.__cause__)}")
        return await http_exception_handler(request, error)

    @app.exception_handler(BodyTimeout)
    async def body_timeout(_request, error: BodyTimeout):
        return error.response()

    @app.exception_handler(ClientDisconnect)
    async def disconnected(_request, _error):
        return error_response(400, "body: the client closed the connection before sending "
                                   "it all")  # never read: the client is gone

    @app.exception_handler(InvalidRequest)
    async def invalid_field(_request, error: InvalidRequest):
        return error_response(422, str(error), [(error.field, error.reason)])

    @app.exception_handler(NotFound)
    async def not_found(_request, error: NotFound):
        return error_response(404, str(error))

    @app.exception_handler(Conflict)
    async def conflict(_request, error: Conflict):
        return error_response(409, str(error))

    async def store_error(_request, error: Exception):
        if isinstance(error, sa.exc.DataError):  # a value past what a column holds
            reason = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
            return error_response(422, f"body: the job store cannot hold a value ({reason})")
        reason = store_unavailable(error)
        if reason is None:  # a bug, not the database's state: the server error it is
            raise error
        log.warning("the job store did not answer: %s", reason)
        return unavailable(reason)

    for kind in STORE_ERRORS:
        app.add_exception_handler(kind, store_error)


def unreadable(cause: BaseException) -> str:
    """Why a body could not be parsed as JSON, for a 400."""
    if isinstance(cause, RecursionError):
        return "JSON nested too deeply to read"
    if isinstance(cause, UnicodeDecodeError):
        return "is not UTF-8 text (JSON bodies are UTF-8; uncompressed)"
    if isinstance(cause, ValueError) and "digits" in str(cause):
        return f"a number too long to read ({str(cause).split(';')[0]})"
    return f"cannot be read as JSON ({type(cause).__name__}: {cause})"


class BodyTimeout(Exception):
    """A request body stopped coming: nothing for `seconds` after `received` bytes (of the
    `declared` Content-Length, when there was one)."""

    def __init__(self, seconds: float, received: int, declared: str = ""):
        super().__init__(f"no body bytes for {seconds:g} s")
        self.seconds, self.received, self.declared = seconds, received, declared

    def response(self) -> JSONResponse:
        of = f" of the {self.declared} its Content-Length says" if self.declared else ""
        return error_response(408, f"body: {self.received} bytes{of} came, then nothing for "
                                   f"{self.seconds:g} s", headers={"Connection": "close"})


def error_response(status: int, detail: str, problems=None, headers=None) -> JSONResponse:
    body = Error(detail=detail, errors=None if problems is None else [
        ErrorItem(field=f, message=m) for f, m in problems])
    return JSONResponse(status_code=status, content=body.model_dump(exclude_none=True),
                        headers=headers)


def unavailable(reason: str) -> JSONResponse:
    return error_response(503, f"job store: {reason}", headers={"Retry-After": str(RETRY_AFTER)})


STORE_ERRORS = (sa.exc.DBAPIError, sa.exc.DisconnectionError, sa.exc.TimeoutError, StoreGone)
