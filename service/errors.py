"""Errors of the render job service. Each is a `WarpshadeError`, so the CLI prints it as one
line; the HTTP layer maps them to status codes (`InvalidRequest` 422, `NotFound` 404,
`Conflict` 409)."""
from __future__ import annotations

from warpshade.errors import WarpshadeError


class InvalidRequest(WarpshadeError):
    """A request field cannot be honoured; the message starts with the field's name."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


class NotFound(WarpshadeError):
    """No such job, frame, scene or output."""


class Conflict(WarpshadeError):
    """The request contradicts the state of the job (e.g. an output another job owns)."""


class ServiceUnavailable(WarpshadeError):
    """The client could not reach the service, or it answered with an error."""
