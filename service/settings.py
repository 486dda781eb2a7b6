"""The one typed settings object of the render job service: every knob with its default, its
description and its limits, in one table. `warpshade serve` / `warpshade worker` build it from
their flags (and `WARPSHADE_TOKEN`), tests build it by hand; nothing builds it at import time.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from warpshade.errors import SettingsError

DEFAULT_PORT = 8470
# Shortest bearer token serve takes: guessing one over the network stays out of reach.
MIN_TOKEN_LENGTH = 16
QUEUES = ("poll", "procrastinate")


def normalize_url(url: str) -> str:
    """A database URL as SQLAlchemy takes it: ``postgresql://`` and ``postgres://`` mean
    psycopg 3 (``postgresql+psycopg://``); SQLite and explicit drivers stay as they are."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


def redact_url(url: str) -> str:
    """The URL with its password hidden, for logs and messages."""
    import sqlalchemy as sa

    try:
        return sa.engine.make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - not a URL: say nothing of it
        return "<database url>"


def _field(default, description: str, **limits):
    return dataclasses.field(default=default, metadata={"description": description, **limits})


@dataclasses.dataclass(frozen=True)
class ServiceSettings:
    """Where the service keeps its state and how it schedules work. Times are in seconds."""

    data_dir: Path = _field(Path("warpshade-data"),
                            "folder for the job database (SQLite, WAL), uploaded scenes and "
                            "outputs (DIR/outputs/<job>/<name>.<frame:04d>.exr)")
    database_url: str | None = _field(None, "job store: postgresql://USER[:PASSWORD]@HOST"
                                            "[:PORT]/DATABASE for many machines (or "
                                            "$WARPSHADE_DB); default sqlite:///DIR/jobs.sqlite "
                                            "(one machine)")
    queue: str = _field("poll", "how workers find frames: poll (they claim from the job "
                                "store) or procrastinate (PostgreSQL only: tasks \"advance "
                                "frame X\" carried by procrastinate, stalled ones swept)")
    host: str = _field("127.0.0.1", "address the HTTP API binds")
    port: int = _field(DEFAULT_PORT, "TCP port of the HTTP API (0: any free port)",
                       min=0, max=65535)
    workers: int = _field(1, "local worker processes started by `serve`", min=0, max=256)
    lease_ttl: float = _field(30.0, "a claimed frame goes back to the queue when its worker "
                                    "has not renewed the lease for this long", min=0.5,
                              max=86400.0)
    token: str | None = _field(None, "bearer token required on every /v1 request when set "
                                     f"(WARPSHADE_TOKEN; at least {MIN_TOKEN_LENGTH} "
                                     "characters)")
    scene_root: Path | None = _field(None, "folder whose USD files jobs may name by path; "
                                           "none: only uploaded scenes")
    more_scene_roots: tuple[Path, ...] = _field((), "further folders a worker's stages may "
                                                    "read from (`warpshade worker --scene-root` "
                                                    "given more than once), for jobs that "
                                                    "carry no roots of their own")
    render_threads: int = _field(1, "threads per render in one worker (1: run one worker "
                                    "per core instead; a canceled render stops when its "
                                    "tiles in flight finish)", min=1, max=1024)
    max_lost: int = _field(3, "a frame whose worker died or hung this many times is failed",
                           min=1, max=100)
    max_retries: int = _field(1, "re-runs of a frame after an internal error (scene errors "
                                 "fail at once: they would fail the same way again)",
                              min=0, max=100)
    block_after: int = _field(3, "a worker whose renders of one job raise this many internal "
                                 "errors claims no more of that job's frames (other workers "
                                 "take them); 0: never block", min=0, max=1000)
    max_upload_bytes: int = _field(256 << 20, "largest scene upload", min=1)
    max_frames: int = _field(10000, "most frames in one job", min=1)
    max_samples_per_frame: int = _field(1 << 28, "largest width · height · spp of one frame "
                                                 "(1 << 28: 4096x4096 at 16 spp)", min=1)
    max_pixels_per_frame: int = _field(4096 * 4096, "largest width · height of one frame "
                                                    "(peak memory: about 33 bytes a pixel; "
                                                    "a frame with AOVs counts 4 times)", min=1)
    max_rays_per_frame: int = _field(4_000_000_000, "most rays one frame may trace, "
                                                    "W·H·spp·(1 + shadow rays per camera ray) "
                                                    "as `warpshade render --max-rays` counts "
                                                    "them (about 10 minutes of one core)", min=1)
    max_rays_per_job: int = _field(200_000_000_000, "most rays one job may trace, over all its "
                                                    "frames", min=1)
    max_scene_dependencies: int = _field(1000, "most layers and assets (textures, clips, usdz "
                                               "members) one job's stage may use", min=1)
    max_scene_prims: int = _field(20000, "most composed prims (instances expanded) one job's "
                                         "stage may hold (reading costs about 1 ms a prim)",
                                  min=1)
    max_json_bytes: int = _field(64 << 10, "largest JSON request body", min=1)
    idempotency_ttl: float = _field(86400.0, "how long POST /v1/jobs remembers an "
                                             "Idempotency-Key: a retry within it returns the "
                                             "key's job; after it the key is forgotten (swept) "
                                             "and a submit under it creates a new job",
                                    min=1.0, max=365 * 86400.0)
    body_timeout: int = _field(10, "seconds a request body may pause before it is refused "
                                   "(408): a Content-Length larger than what is sent, a stalled "
                                   "upload", min=1, max=3600)
    preview_max_side: int = _field(1024, "longest side of a frame's preview.png (bigger frames "
                                         "are box-filtered down, read a band at a time)",
                                   min=16, max=16384)
    max_jobs_listed: int = _field(1000, "most jobs one GET /v1/jobs returns", min=1)
    poll_interval: float = _field(0.25, "how often an idle worker looks for work",
                                  min=0.01, max=60.0)
    check_interval: float = _field(300.0, "how often `serve` re-checks the size and sha256 of "
                                          "published frames (also once at start)",
                                   min=1.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            low, high = f.metadata.get("min"), f.metadata.get("max")
            if value is None or (low is None and high is None):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SettingsError(f"{f.name}: {value!r} is not a number")
            if (low is not None and value < low) or (high is not None and value > high):
                bounds = f"{low if low is not None else '-inf'}..{high if high is not None else 'inf'}"
                raise SettingsError(f"{f.name}: {value!r} is outside {bounds}")
        object.__setattr__(self, "data_dir", Path(self.data_dir).absolute())
        if self.token is not None and len(self.token) < MIN_TOKEN_LENGTH:
            raise SettingsError(f"token: {len(self.token)} characters is too short to guess "
                                f"at; use at least {MIN_TOKEN_LENGTH} (e.g. `openssl rand "
                                "-hex 16`)")
        if self.database_url is not None:
            url = normalize_url(self.database_url)
            if not url.startswith(("sqlite", "postgresql")):
                raise SettingsError(f"database_url: {redact_url(url)} is neither SQLite nor "
                                    "PostgreSQL (postgresql://USER@HOST:PORT/DATABASE)")
            object.__setattr__(self, "database_url", url)
        if self.queue not in QUEUES:
            raise SettingsError(f"queue: {self.queue!r} is not one of {', '.join(QUEUES)}")
        if self.queue == "procrastinate" and not self.db_url.startswith("postgresql"):
            raise SettingsError("queue: procrastinate needs a PostgreSQL job store "
                                "(--db postgresql://...)")
        if self.scene_root is not None:
            root = Path(self.scene_root)
            if not root.is_dir():
                raise SettingsError(f"scene_root: {root} is not a folder")
            object.__setattr__(self, "scene_root", root.resolve())
        more = []
        for root in map(Path, self.more_scene_roots):
            if not root.is_dir():
                raise SettingsError(f"more_scene_roots: {root} is not a folder")
            more.append(root.resolve())
        object.__setattr__(self, "more_scene_roots", tuple(more))

    # Derived intervals: a lease survives two missed heartbeats; a sweep runs twice per TTL,
    # so a dead worker's frame is back in the queue within lease_ttl + sweep_interval.
    @property
    def heartbeat_interval(self) -> float:
        return self.lease_ttl / 3.0

    @property
    def sweep_interval(self) -> float:
        return self.lease_ttl / 2.0

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'jobs.sqlite'}"

    @property
    def scenes_dir(self) -> Path:
        return self.data_dir / "scenes"

    @property
    def outputs_dir(self) -> Path:
        return self.data_dir / "outputs"

    def replace(self, **changes) -> "ServiceSettings":
        return dataclasses.replace(self, **changes)

    @classmethod
    def describe(cls) -> list[tuple[str, object, str]]:
        """(name, default, description) of every setting."""
        return [(f.name, f.default, f.metadata["description"]) for f in dataclasses.fields(cls)]


def database_from_env() -> str | None:
    """WARPSHADE_DB (the job store's URL), or None when unset or empty."""
    return os.environ.get("WARPSHADE_DB") or None


def token_from_env() -> str | None:
    """WARPSHADE_TOKEN, or None when unset or empty."""
    return os.environ.get("WARPSHADE_TOKEN") or None
