"""Warnings gathered while reading a stage: one line per kind, naming the prims."""
from __future__ import annotations

import logging

log = logging.getLogger("warpshade")

# How many prim paths a warning lists before "+N more".
LISTED_PRIMS = 4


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

