"""Files under the output root: a frame's final EXR, the temporary files an attempt writes
beside it (`.NAME.attemptN.WORKER.tmp.exr`, and the EXR writer's own `..NAME.attemptN.*`),
and their checksums."""
from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path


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
    for tmp in final.parent.glob(f".{final.name}.attempt{attempt}.*.tmp.exr"):
        with contextlib.suppress(FileNotFoundError):
            if sha256_file(tmp) == (size, sha256):
                os.replace(tmp, final)
                fsync_dir(final.parent)
                return tmp
    return None


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
