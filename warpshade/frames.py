"""Frame ranges and per-frame output paths, the way usdrecord and husk users write them.

FRAMESPEC (usdrecord): comma-separated items, each a time (``101``), a range ``start:end``
(inclusive, step 1), or a range with a step ``start:endxstep`` (``101:109x2``). Output paths
carry a frame token: ``#`` runs (``####`` is the frame padded to 4 digits) or Houdini-style
``$F`` / ``$F4``.
"""
from __future__ import annotations

import re

from .errors import SettingsError

MAX_FRAMES = 100_000
_ITEM = re.compile(r"\s*(-?\d+(?:\.\d+)?)(?:\s*:\s*(-?\d+(?:\.\d+)?)(?:\s*x\s*(\d+(?:\.\d+)?))?)?\s*")
_TOKEN = re.compile(r"#+|\$F(\d*)")


def parse_framespec(text: str) -> list[float]:
    """The times a FRAMESPEC names, in order, without repeats."""
    times: list[float] = []
    for item in text.split(","):
        match = _ITEM.fullmatch(item)
        if not match:
            raise SettingsError(f"--frames: {item.strip()!r} is not a frame, START:END or "
                                f"START:ENDxSTEP (in {text!r})")
        start = float(match[1])
        end = float(match[2]) if match[2] is not None else start
        step = float(match[3]) if match[3] is not None else 1.0
        if step <= 0:
            raise SettingsError(f"--frames: step {match[3]} in {item.strip()!r} must be > 0")
        if end < start:
            raise SettingsError(f"--frames: {item.strip()!r} ends before it starts")
        count = int((end - start) / step + 1e-9) + 1
        if len(times) + count > MAX_FRAMES:
            raise SettingsError(f"--frames: {text!r} names more than {MAX_FRAMES} frames")
        for k in range(count):
            t = start + k * step
            if t not in times:
                times.append(t)
    return times


def has_frame_token(path: str) -> bool:
    return _TOKEN.search(path) is not None


def frame_path(template: str, time: float) -> str:
    """`template` with its frame tokens replaced: ``out.####.exr`` at 7 → ``out.0007.exr``;
    a fractional time keeps 3 decimals (``out.0007.500.exr``)."""
    def replace(match: re.Match) -> str:
        token = match[0]
        width = len(token) if token.startswith("#") else int(match[1] or 1)
        whole = int(time) if time >= 0 else -int(-time)
        text = f"{whole:0{width}d}" if whole >= 0 else f"-{-whole:0{width}d}"
        if time != int(time):
            text += f"{abs(time - int(time)):.3f}"[1:]
        return text

    return _TOKEN.sub(replace, template)
