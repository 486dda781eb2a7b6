"""Files under the output root: a frame's final EXR, the temporary files an attempt writes
beside it (`.NAME.attemptN.WORKER.tmp.exr`, and the EXR writer's own `..NAME.attemptN.*`),
the whole EXR an attempt keeps while its publish waits for the database
(`.NAME.writtenN.WORKER.exr`), their checksums, and the check of published files against
what the store recorded."""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from pathlib import Path

log = logging.getLogger("warpshade.service")


def sha256_file(path: str | os.PathLike) -> tuple[int, str]:
    """(size, hex sha256) of a file."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
            size += len(chunk)
    return size, digest.hexdigest()


def attempt_temp(final: Path, attempt: int, worker_id: str) -> Path:
    """Where `worker_id` writes attempt `attempt` of the frame published at `final`."""
    return final.parent / f".{final.name}.attempt{attempt}.{worker_id}.tmp.exr"


def written_temp(final: Path, attempt: int, worker_id: str) -> Path:
    """Where `worker_id` keeps attempt `attempt`'s whole, hashed EXR while its publish waits
    for the database (`Worker`): a name `remove_partial_outputs` leaves alone, so that a
    sweep of the attempt's lease does not delete what the publish is about to commit."""
    return final.parent / f".{final.name}.written{attempt}.{worker_id}.exr"


def remove_stale_written(final: Path, attempt: int) -> list[Path]:
    """Delete the `written_temp` files of attempts before `attempt` (their workers died
    waiting for the database): once the frame is claimed again they can never publish."""
    removed = []
    for path in final.parent.glob(f".{final.name}.written*.exr"):
        number = path.name[len(f".{final.name}.written"):].partition(".")[0]
        if number.isdigit() and int(number) < attempt:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed.append(path)
    return removed


def remove_partial_outputs(final: Path, attempt: int) -> list[Path]:
    """Delete what an attempt may have left beside its final path: its temporary EXR and
    the EXR writer's own temporary file, both named after the attempt."""
    removed = []
    pattern = f".{final.name}.attempt{attempt}.*"
    for path in [*final.parent.glob(pattern), *final.parent.glob("." + pattern)]:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            removed.append(path)
    return removed


def finish_rename(final: Path, attempt: int, size: int, sha256: str) -> Path | None:
    """A worker that died between publishing attempt `attempt` and renaming its temporary
    EXR to `final` left the published bytes under the temporary name: rename them now.
    Returns the file renamed, or None when no temporary file holds exactly those bytes."""
    for tmp in [*final.parent.glob(f".{final.name}.attempt{attempt}.*.tmp.exr"),
                *final.parent.glob(f".{final.name}.written{attempt}.*.exr")]:
        with contextlib.suppress(FileNotFoundError):
            if sha256_file(tmp) == (size, sha256):
                os.replace(tmp, final)
                fsync_dir(final.parent)
                return tmp
    return None


def check_published(outputs_dir: Path, published) -> list[tuple[object, str]]:
    """The published frames (rows with job_id, frame, output, attempt, size, sha256) whose
    file under `outputs_dir` is missing or differs from its record, each with the reason.
    A missing file whose published bytes wait under the attempt's temporary name (its
    worker died between publish and rename) is renamed instead; the attempt's other
    temporary files beside a missing file are removed. Hashes every file it finds."""
    bad = []
    for row in published:
        path = outputs_dir / row.output
        if not path.is_file():
            if finish_rename(path, row.attempt, row.size, row.sha256) is not None:
                log.warning("job %s frame %s: its worker died before renaming the "
                            "published file; renamed", row.job_id, row.frame)
                continue
            remove_partial_outputs(path, row.attempt)
            bad.append((row, "output missing"))
            continue
        size, digest = sha256_file(path)
        if (size, digest) != (row.size, row.sha256):
            bad.append((row, f"output changed (size {size}, sha256 {digest[:12]}, "
                             f"recorded {row.size}, {row.sha256[:12]})"))
    return bad


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
