"""HTTP/1.1 connections whose malformed or oversized requests get an answer naming the fault.

uvicorn answers a request that h11 cannot parse with a plain-text "Invalid HTTP request
received." and closes the socket at once, so a client still sending a long header sees a
reset connection instead. And h11 bounds a request's head only while it arrives in pieces:
one that arrives in a single read may be of any size. Here (`Protocol`, uvicorn's h11
protocol with three changes):

- the request line and headers are bounded, `MAX_HEAD_BYTES` in all, however they arrive;
- the answer is the API's `Error` body (api_errors.py): 431 for a head over the limit, naming
  the header that was too long where it is known, else 400 with h11's reason (a
  Content-Length that is not a number, two that disagree, a bad header line) or ours (both a
  Content-Length and a Transfer-Encoding: RFC 9112 says to treat it as an error);
- after it the connection is half-closed and what the client still sends is read and
  dropped for at most `DRAIN_SECONDS`, so that the client reads the answer.
"""
from __future__ import annotations

import json
import re

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

# Longest request line and headers taken (bytes): far above what the API's own headers need
# (an Authorization bearer, an Idempotency-Key of at most 200 characters).
MAX_HEAD_BYTES = 32 * 1024
# How long a refused connection's incoming bytes are read and dropped before it is closed.
DRAIN_SECONDS = 2.0
# Bytes kept of the header line being received, to name it when it runs over the limit.
NAME_BYTES = 64
TOKEN = re.compile(rb"[!#$%&'*+.^_`|~0-9A-Za-z-]+")


class _Connection:
    """An h11.Connection that bounds a request's head and tells its protocol the error it
    raised."""

    def __init__(self, conn: h11.Connection, protocol: "Protocol"):
        self._conn, self._protocol = conn, protocol

    def __getattr__(self, name):
        return getattr(self._conn, name)

    def next_event(self):
        try:
            event = self._conn.next_event()
        except h11.RemoteProtocolError as error:
            self._protocol.fault = error
            raise
        if isinstance(event, h11.Request):
            names = {k.lower() for k, _ in event.headers}
            if {b"content-length", b"transfer-encoding"} <= names:
                # RFC 9112 6.3: a sign of request smuggling, to be handled as an error.
                self._protocol.fault = h11.RemoteProtocolError(
                    "both Content-Length and Transfer-Encoding: send one or the other")
                raise self._protocol.fault
            sizes = [(len(k) + len(v) + 4, k) for k, v in event.headers]
            total = len(event.method) + len(event.target) + 12 + sum(s for s, _ in sizes)
            if total > MAX_HEAD_BYTES:
                largest = max(sizes, default=(0, b""))[1]
                self._protocol.fault = HeadTooLong(total, largest)
                raise self._protocol.fault
        return event


class HeadTooLong(h11.RemoteProtocolError):
    def __init__(self, size: int | None, header: bytes | None):
        super().__init__("request head too long", error_status_hint=431)
        self.size, self.header = size, header


class Protocol(H11Protocol):
    """uvicorn's h11 protocol, answering a malformed request as the module says (pass as
    ``uvicorn.Config(http=Protocol, h11_max_incomplete_event_size=MAX_HEAD_BYTES)``)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.conn = _Connection(self.conn, self)
        self.fault: h11.RemoteProtocolError | None = None
        self._draining = False
        self._line = b""  # the start of the header line being received

    def data_received(self, data: bytes) -> None:
        if self._draining:
            return
        if self.conn.their_state is h11.IDLE:  # still reading a request's head
            cut = data.rfind(b"\n")
            if cut >= 0:
                self._line = data[cut + 1:cut + 1 + NAME_BYTES]
            elif len(self._line) < NAME_BYTES:
                self._line += data[:NAME_BYTES - len(self._line)]
        super().data_received(data)

    def send_400_response(self, msg: str) -> None:
        status, detail = self._describe()
        body = json.dumps({"detail": detail}).encode()
        event = h11.Response(status_code=status, reason=_REASONS.get(status, b"Bad Request"),
                             headers=[(b"content-type", b"application/json"),
                                      (b"content-length", str(len(body)).encode()),
                                      (b"connection", b"close")])
        for part in (event, h11.Data(data=body), h11.EndOfMessage()):
            self.transport.write(self.conn.send(part))
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self._draining = True
        self.loop.call_later(DRAIN_SECONDS, self.transport.close)

    def _describe(self) -> tuple[int, str]:
        fault = self.fault
        if isinstance(fault, HeadTooLong) or getattr(fault, "error_status_hint", 400) == 431:
            header = getattr(fault, "header", None)
            which = f" (the longest: {header.decode('latin-1')})" if header else ""
            if header is None:  # still arriving: the header line it was in
                name = self._line.split(b":", 1)[0]
                if b":" in self._line and TOKEN.fullmatch(name):
                    which = f" (at the header {name.decode('latin-1')})"
            size = getattr(fault, "size", None)
            length = f"are {size} bytes" if size else "run past the limit"
            return 431, (f"headers: the request line and headers {length}{which}; this "
                         f"service takes at most {MAX_HEAD_BYTES} bytes")
        reason = str(fault) if fault is not None else "malformed"
        return 400, f"request: not a valid HTTP/1.1 request ({reason})"


_REASONS = {400: b"Bad Request", 431: b"Request Header Fields Too Large"}
