"""Frame lists and per-frame output paths: one syntax for `warpshade render --frames`,
`warpshade submit --frames` and the `frames` of POST /v1/jobs.

FRAMESPEC (usdrecord's): comma-separated items, each a time (``101``), a range ``101:109``
(inclusive, step 1) or a range with a step ``101:109x2``; ``-`` between the two ends reads
the same as ``:`` (``1-9``, ``1-9x2``: the service's first spelling). Times may be
fractional or negative (``-2:2x0.5``); a render job's frames are whole frames from 0
(``whole=True``), since each one names its output file.

Output paths carry a frame token: ``#`` runs (``####`` is the frame padded to 4 digits) or
Houdini-style ``$F`` / ``$F4``. The service's templates also take the fields ``{frame}``,
``{job}`` and ``{name}`` (service/jobs.py).
"""
from __future__ import annotations

import re

from .errors import SettingsError

MAX_FRAMES = 100_000
# The FRAMESPEC's forms, as every front end's help shows them.
FRAMESPEC_FORMS = "N, A:B, A:BxSTEP, comma-separated; A-B for A:B (e.g. 101:109x2, 1-9, 1,5,10)"
_TOKEN = re.compile(r"#+|\$F(\d*)")


def _item_pattern(number: str, step: str) -> re.Pattern:
    return re.compile(rf"\s*({number})\s*(?:[:-]\s*({number})\s*(?:x\s*({step})\s*)?)?")


# One item of a FRAMESPEC: times (signed, fractional), or whole frames from 0.
_ITEM = {False: _item_pattern(r"-?\d+(?:\.\d+)?", r"\d+(?:\.\d+)?"),
         True: _item_pattern(r"\d+", r"\d+")}
# Largest whole frame (and step): nine digits, within what a job's store holds (2^31 - 1).
MAX_WHOLE_FRAME = 999_999_999
# Largest magnitude of a time (a float64 holds every whole number up to 2^53 exactly).
MAX_TIME = 2.0 ** 53


def parse_framespec(text: str, *, whole: bool = False, limit: int = MAX_FRAMES) -> list[float]:
    """The times a FRAMESPEC names, in order, without repeats. `whole`: only whole frames from
    0. Raises SettingsError naming the field ``frames`` and the item at fault."""
    if not isinstance(text, str) or not text.strip():
        raise SettingsError(f"{text!r} is not a frame list such as 101:109x2", field="frames")
    times: dict[float, None] = {}
    for item in (part.strip() for part in text.split(",")):
        match = _ITEM[whole].fullmatch(item)
        if not match:
            frames = " in whole frames from 0" if whole else ""
            raise SettingsError(f"{item!r} is not N, A-B or A-BxSTEP{frames} (':' or '-' "
                                "between A and B, e.g. 101:109x2)", field="frames")
        numbers = [match[k] for k in (1, 2, 3) if match[k] is not None]
        largest = MAX_WHOLE_FRAME if whole else MAX_TIME
        # Digits first: a number of thousands of digits is never converted.
        if any(len(n.split(".")[0].lstrip("-")) > 20 or abs(float(n)) > largest
               for n in numbers):
            raise SettingsError(f"{item!r}: a {'frame' if whole else 'time'} or step is at "
                                f"most {largest:.16g}", field="frames")
        start = float(match[1])
        end = float(match[2]) if match[2] is not None else start
        step = float(match[3]) if match[3] is not None else 1.0
        if step <= 0:
            raise SettingsError(f"{item!r} is an empty range (step {match[3]}: a step is above "
                                "0)", field="frames")
        if end < start:
            raise SettingsError(f"{item!r} is an empty range (it ends before it starts)",
                                field="frames")
        count = int((end - start) / step + 1e-9) + 1
        if len(times) + count > limit:
            raise SettingsError(f"{text!r} is more than {limit} frames", field="frames")
        times.update((start + k * step, None) for k in range(count))
    return list(times)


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
