"""Warnings gathered while reading a stage: one line per kind, naming the prims; and USD's own
diagnostics (composition, asset resolution, value reads) caught as such one-line warnings
instead of Tf's multi-line messages on stderr."""
from __future__ import annotations

import contextlib
import logging
import re

from pxr import UsdUtils

log = logging.getLogger("warpshade")

# How many prim paths a warning lists before "+N more".
LISTED_PRIMS = 4
# How long one USD message may be in a warning line.
USD_MESSAGE_CHARS = 300
# Composition errors end in "(instantiating stage on stage @root@ <0x55d4569225b0>)": the
# address says nothing to a user.
_STAGE_SUFFIX = re.compile(r"\s*\(instantiating stage on stage @[^@]*@ <0x[0-9a-fA-F]+>\)")


class Diagnostics:
    def __init__(self):
        self._by_kind: dict[str, list[str]] = {}

    def warn(self, kind: str, prim_path: str = "") -> None:
        """Record that `kind` (e.g. "unsupported prim type Cylinder") applies to a prim."""
        paths = self._by_kind.setdefault(kind, [])
        if prim_path and prim_path not in paths:
            paths.append(prim_path)

    def lines(self) -> list[str]:
        out = []
        for kind, paths in self._by_kind.items():
            shown = ", ".join(paths[:LISTED_PRIMS])
            more = f" (+{len(paths) - LISTED_PRIMS} more)" if len(paths) > LISTED_PRIMS else ""
            out.append(f"{kind}: {shown}{more}" if paths else kind)
        return out


@contextlib.contextmanager
def usd_diagnostics():
    """Catch USD's warnings and status messages (Tf diagnostics) posted while the block runs.
    Yields a list that, when the block ends, holds one line per kind of message (USD's source
    function and line): its first message on one line, and how many more of that kind there
    were. Errors still reach Python as Tf.ErrorException."""
    delegate = UsdUtils.CoalescingDiagnosticDelegate()
    lines: list[str] = []
    try:
        yield lines
    finally:
        lines.extend(usd_lines(delegate.TakeUncoalescedDiagnostics()))
        del delegate  # unregisters it: Tf prints its own messages again


def usd_lines(items) -> list[str]:
    """One line per kind (source function and line) of Tf diagnostics, in order of arrival."""
    kinds: dict[tuple, list[str]] = {}
    for item in items:
        message = _STAGE_SUFFIX.sub("", " ".join(str(item.commentary).split()))
        kinds.setdefault((item.sourceFunction, item.sourceLineNumber), []).append(message)
    out = []
    for messages in kinds.values():
        first = messages[0]
        if len(first) > USD_MESSAGE_CHARS:
            first = first[:USD_MESSAGE_CHARS - 1] + "…"
        more = f" (+{len(messages) - 1} more like it)" if len(messages) > 1 else ""
        out.append(f"USD: {first}{more}")
    return out
