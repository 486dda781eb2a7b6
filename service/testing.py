"""PostgreSQL for the service's tests: one fresh database per test run on the server that
``$WARPSHADE_TEST_DSN`` names (default: the local one `scripts/postgres.sh` starts), and one
fresh schema in it per test, dropped after the test; the database is dropped when the run
ends. Every store of a test (in the test process and in the `serve` and `worker` processes it
starts) reaches its schema through the URL's ``options=-csearch_path=...``.

Where PostgreSQL cannot be reached the PostgreSQL tests are skipped, except in CI
(``CI=true``), where they fail: CI must never pass on SQLite alone.

`PrivatePostgres` is a server of a test's own, to stop and start (an outage).

`stop_process` ends a process a test started (SIGTERM, then SIGKILL).

`full_volume` mounts a small tmpfs and fills it (a full output disk, or upload store).

`launch_chromium` starts the headless browser of the dashboard's test and screenshot.
"""
from __future__ import annotations

import atexit
import contextlib
import os
import secrets
import signal
import subprocess
import urllib.parse

DSN_ENV = "WARPSHADE_TEST_DSN"
DEFAULT_DSN = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
CONNECT_TIMEOUT = 5


def test_dsn() -> str:
    from .settings import normalize_url

    return normalize_url(os.environ.get(DSN_ENV) or DEFAULT_DSN)


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


class TestDatabase:
    """A database of its own for this test run; `new_schema()` gives each test a URL."""

    __test__ = False  # not a pytest test class

    def __init__(self, dsn: str):
        import sqlalchemy as sa
        from sqlalchemy.pool import NullPool

        self.dsn = dsn
        self.name = f"warpshade_test_{os.getpid()}_{secrets.token_hex(4)}"
        self._admin = sa.create_engine(dsn, isolation_level="AUTOCOMMIT", poolclass=NullPool,
                                       connect_args={"connect_timeout": CONNECT_TIMEOUT})
        with self._admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{self.name}"'))
        self.url = sa.engine.make_url(dsn).set(database=self.name).render_as_string(
            hide_password=False)
        self._engine = sa.create_engine(self.url, isolation_level="AUTOCOMMIT",
                                        poolclass=NullPool)
        self._closed = False

    def new_schema(self) -> str:
        """A URL whose connections see only a new, empty schema."""
        import sqlalchemy as sa

        schema = f"t_{secrets.token_hex(6)}"
        with self._engine.connect() as conn:
            conn.execute(sa.text(f'CREATE SCHEMA "{schema}"'))
        options = urllib.parse.quote(f"-csearch_path={schema}")
        return f"{self.url}?options={options}"

    def drop_schema(self, url: str) -> None:
        import sqlalchemy as sa

        options = urllib.parse.parse_qs(urllib.parse.urlsplit(url).query)["options"][0]
        schema = options.split("=", 1)[1]
        with self._engine.connect() as conn:
            conn.execute(sa.text("SET lock_timeout = '10s'"))
            try:
                conn.execute(sa.text(f'DROP SCHEMA "{schema}" CASCADE'))
            except sa.exc.DBAPIError:
                pass  # still in use somewhere: the database goes at the end of the run

    def close(self) -> None:
        import sqlalchemy as sa

        if self._closed:
            return
        self._closed = True
        self._engine.dispose()
        with self._admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)'))
        self._admin.dispose()


_database: TestDatabase | None = None
_unreachable: str | None = None


def database() -> TestDatabase:
    """This run's test database, created on first use; skips (fails in CI) the calling test
    when PostgreSQL cannot be reached."""
    global _database, _unreachable
    import pytest

    if _database is None and _unreachable is None:
        dsn = test_dsn()
        try:
            _database = TestDatabase(dsn)
        except Exception as error:  # noqa: BLE001 - any reason: say it once, for every test
            from .settings import redact_url

            reason = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
            _unreachable = (f"PostgreSQL at {redact_url(dsn)} (${DSN_ENV}) is unreachable: "
                            f"{reason}")
        else:
            atexit.register(_database.close)
    if _database is None:
        if in_ci():
            pytest.fail(f"{_unreachable} (CI=true: the PostgreSQL tests must run; "
                        "scripts/postgres.sh starts it)", pytrace=False)
        pytest.skip(_unreachable)
    return _database


DATABASES = ("sqlite", "postgresql")


def database_url(kind: str):
    """For a test parametrized over `DATABASES`: None (the SQLite default in the test's data
    folder) or a fresh PostgreSQL schema's URL; yields, then drops the schema."""
    if kind == "sqlite":
        yield None
        return
    db = database()
    url = db.new_schema()
    try:
        yield url
    finally:
        db.drop_schema(url)


# -- a private PostgreSQL server, for outages ------------------------------------------------

POSTGRES_BINS = "/usr/lib/postgresql"  # Debian's packages: /usr/lib/postgresql/<major>/bin


class PrivatePostgres:
    """A PostgreSQL server of the test's own (initdb into a new temporary folder, trust
    authentication, a free loopback port), which a test may stop and start again to make an
    outage without touching the shared server. Run as the ``postgres`` user when the test
    runs as root. `url` reaches its ``postgres`` database; `close()` stops it and removes its
    folder. Skips the calling test where no server binaries are installed."""

    __test__ = False

    def __init__(self):
        import glob
        import pathlib
        import shutil
        import tempfile

        import pytest

        found = sorted(glob.glob(f"{POSTGRES_BINS}/*/bin/pg_ctl"))
        if not found:
            pytest.skip(f"no PostgreSQL server binaries under {POSTGRES_BINS}")
        self.bin = pathlib.Path(found[-1]).parent
        # Not under pytest's tmp_path: the postgres user must reach it.
        self.folder = pathlib.Path(tempfile.mkdtemp(prefix="warpshade-pg-"))
        if os.geteuid() == 0:
            shutil.chown(self.folder, "postgres", "postgres")
        self.port = _free_port()
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"
        self._run("initdb", "-D", str(self.folder / "db"), "-U", "postgres", "-A", "trust",
                  "--no-sync")
        self.start()

    def _run(self, tool: str, *args: str) -> None:
        import subprocess

        command = [str(self.bin / tool), *args]
        if os.geteuid() == 0:
            command = ["runuser", "-u", "postgres", "--", *command]
        done = subprocess.run(command, capture_output=True, text=True, cwd="/")
        if done.returncode != 0:
            raise RuntimeError(f"{tool} exited {done.returncode}: {done.stderr.strip()}")

    def start(self) -> None:
        self._run("pg_ctl", "-D", str(self.folder / "db"), "-w", "-l",
                  str(self.folder / "server.log"), "-o",
                  f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 "
                  "-c fsync=off", "start")

    def stop(self) -> None:
        """Stop now: open connections are cut (``-m immediate``), as a crash would."""
        self._run("pg_ctl", "-D", str(self.folder / "db"), "-w", "-m", "immediate", "stop")

    def close(self) -> None:
        import shutil

        with contextlib.suppress(RuntimeError):  # already stopped
            self.stop()
        shutil.rmtree(self.folder, ignore_errors=True)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# -- processes a test started ------------------------------------------------------------------

def stop_process(proc, grace: float = 30.0) -> None:
    """End a `subprocess.Popen` the test started (a worker): SIGTERM, so that it hands its
    frames back, then SIGKILL after `grace` seconds. Nothing when it has exited."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


# -- a full disk -------------------------------------------------------------------------------

@contextlib.contextmanager
def full_volume(folder, size: str = "1m"):
    """`folder` (created) on a tmpfs of `size`, filled to its last byte; yields a function
    that frees the space. Yields None where mounting is refused (not root, not Linux): the
    test then injects the error instead. Unmounted after."""
    import pathlib
    import subprocess

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(folder)], capture_output=True).returncode == 0
    if not mounted:
        yield None
        return
    filler = folder / "filler"
    try:
        with open(filler, "wb", buffering=0) as f:
            with contextlib.suppress(OSError):  # ENOSPC: full (tmpfs allocates pages)
                while True:
                    f.write(b"\0" * 4096)
        yield filler.unlink
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=True)


# -- a headless browser, for the dashboard ---------------------------------------------------

CHROMIUM = "/usr/bin/chromium"  # Debian's package (scripts/chromium.sh installs it)
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync")


def launch_chromium(playwright):
    """Debian's chromium, headless, driven by Playwright (`playwright.sync_api`), in a fresh
    temporary profile that Playwright removes at close. Playwright's own browser download is
    never used. Raises playwright's Error when the browser cannot start."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True,
                                      args=list(CHROMIUM_ARGS))
