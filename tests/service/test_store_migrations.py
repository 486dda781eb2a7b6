"""The store's schema versions, on SQLite and PostgreSQL: a database created at any version
and migrated step by step equals a fresh one (tables, columns, types, keys, indexes, as
SQLAlchemy reflects them); a database made before versions were recorded, by the store of
the release before them (its tables from ``create_all`` and ad-hoc ``ALTER TABLE``), opens,
is recorded at its version and keeps its jobs; a database a newer warpshade migrated is
refused."""
from __future__ import annotations

import pytest
import sqlalchemy as sa

from service import testing
from service.store import JobStore, open_store
from service.store.migrations import LATEST, LEGACY_MARKS, MIGRATIONS, recorded_version
from service.store.schema import schema_migrations
from service.settings import ServiceSettings
from warpshade.errors import WarpshadeError

NOW = 1_000_000.0


@pytest.fixture(params=testing.DATABASES)
def new_url(request, tmp_path):
    """A factory of empty databases of one kind: SQLite files, or PostgreSQL schemas."""
    made = []

    def new(name: str) -> str:
        if request.param == "sqlite":
            return f"sqlite:///{tmp_path / name}.sqlite"
        made.append(testing.database().new_schema())
        return made[-1]

    yield new
    for url in made:
        testing.database().drop_schema(url)


def open_at(url: str, version: int, record: bool) -> None:
    """Make a database at `version` by migrations 1..version; `record`: in
    ``schema_migrations`` (else as a release before versions were recorded left it)."""
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        if record:
            schema_migrations.create(conn)
        for migration in MIGRATIONS[:version]:
            migration.upgrade(conn)
            if record:
                conn.execute(schema_migrations.insert().values(
                    version=migration.version, name=migration.name, applied_at=0.0))
    engine.dispose()


def reflected(url: str) -> dict:
    """Every table of the database as SQLAlchemy reflects it."""
    engine = sa.create_engine(url)
    inspector = sa.inspect(engine)
    schema = {}
    for table in sorted(inspector.get_table_names()):
        schema[table] = {
            "columns": [(c["name"], str(c["type"]), c["nullable"], c["default"])
                        for c in inspector.get_columns(table)],
            "primary key": inspector.get_pk_constraint(table)["constrained_columns"],
            "foreign keys": sorted((tuple(f["constrained_columns"]), f["referred_table"],
                                    tuple(f["referred_columns"]))
                                   for f in inspector.get_foreign_keys(table)),
            "unique": sorted((u["name"] or "", tuple(u["column_names"]))
                             for u in inspector.get_unique_constraints(table)),
            "indexes": sorted((i["name"], tuple(i["column_names"]), bool(i["unique"]))
                              for i in inspector.get_indexes(table)),
        }
    engine.dispose()
    return schema


def versions(url: str) -> list[tuple[int, str, bool]]:
    """(version, name, whether its applied time is known) of each recorded migration."""
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(sa.select(schema_migrations).order_by(
            schema_migrations.c.version)).all()
    engine.dispose()
    return [(r.version, r.name, r.applied_at is not None) for r in rows]


def fresh_schema(new_url) -> dict:
    url = new_url("fresh")
    JobStore(url, clock=lambda: NOW).close()
    return reflected(url)


def test_the_migrations_are_numbered_one_per_change():
    assert [(m.version, m.name) for m in MIGRATIONS] == [
        (1, "initial"), (2, "renders"), (3, "worker_failures"), (4, "worker_capabilities"),
        (5, "idempotency_keys")]
    assert LATEST == 5


def test_a_fresh_database_is_recorded_at_the_latest_version(new_url):
    url = new_url("fresh")
    JobStore(url, clock=lambda: NOW).close()
    assert versions(url) == [(m.version, m.name, True) for m in MIGRATIONS]
    assert sorted(reflected(url)) == ["attempts", "frames", "idempotency_keys", "jobs",
                                      "renders", "scenes", "schema_migrations",
                                      "worker_failures", "workers"]


@pytest.mark.parametrize("version", range(1, LATEST + 1))
def test_a_database_at_any_version_migrated_step_by_step_equals_a_fresh_one(new_url, version):
    url = new_url(f"at{version}")
    open_at(url, version, record=True)
    JobStore(url, clock=lambda: NOW).close()
    assert reflected(url) == fresh_schema(new_url)
    # Versions up to `version` were there (applied at 0.0); the rest applied at open.
    assert versions(url) == [(m.version, m.name, True) for m in MIGRATIONS]
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        applied = dict(conn.execute(sa.select(schema_migrations.c.version,
                                              schema_migrations.c.applied_at)).all())
        assert recorded_version(conn) == LATEST
    engine.dispose()
    assert applied == {m.version: (0.0 if m.version <= version else NOW) for m in MIGRATIONS}
    JobStore(url, clock=lambda: NOW + 1).close()  # a second open has nothing to apply
    assert versions(url) == [(m.version, m.name, True) for m in MIGRATIONS]


# Only the versions of LEGACY_MARKS were ever left unrecorded.
@pytest.mark.parametrize("version", range(1, len(LEGACY_MARKS) + 1))
def test_a_database_made_before_versions_were_recorded_is_found_at_its_version(
        new_url, version):
    url = new_url(f"legacy{version}")
    open_at(url, version, record=False)
    JobStore(url, clock=lambda: NOW).close()
    assert reflected(url) == fresh_schema(new_url)
    # What was there has no known time; what was applied now has.
    assert versions(url) == [(m.version, m.name, m.version > version) for m in MIGRATIONS]


def test_workers_registered_before_capabilities_list_with_none(new_url):
    url = new_url("before-capabilities")
    open_at(url, 3, record=False)
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(sa.text("INSERT INTO workers (id, host, pid, state, started_at, "
                             "last_heartbeat) VALUES ('old-worker', 'h', 1, 'idle', 0, 0)"))
    engine.dispose()
    store = JobStore(url, clock=lambda: NOW)
    store.register_worker("new-worker", "h", 2, {"device": "cpu", "threads": 1})
    listed = {w["id"]: w["capabilities"] for w in store.list_workers(lease_ttl=10 ** 7)}
    assert listed == {"old-worker": {}, "new-worker": {"device": "cpu", "threads": 1}}
    store.close()


# What the store of the last release before recorded versions created (its ``create_all``,
# as SQLAlchemy compiles it for SQLite and PostgreSQL; {serial} is INTEGER or SERIAL), and a
# job in it: two frames, one published with its attempt and render, one queued; a worker
# with its capabilities, blocked from the job after three failures.
TODAYS_STORE = """
CREATE TABLE jobs (id {serial} NOT NULL, name VARCHAR(100) NOT NULL, scene TEXT NOT NULL,
    scene_path TEXT NOT NULL, render JSON NOT NULL, output TEXT NOT NULL,
    priority INTEGER NOT NULL, paused BOOLEAN NOT NULL, canceled BOOLEAN NOT NULL,
    created_at FLOAT NOT NULL, finished_at FLOAT, PRIMARY KEY (id));
CREATE TABLE scenes (id VARCHAR(64) NOT NULL, filename VARCHAR(255) NOT NULL,
    format VARCHAR(8) NOT NULL, size BIGINT NOT NULL, created_at FLOAT NOT NULL,
    PRIMARY KEY (id));
CREATE TABLE workers (id VARCHAR(100) NOT NULL, host VARCHAR(255) NOT NULL,
    pid INTEGER NOT NULL, state VARCHAR(16) NOT NULL, frame_id INTEGER,
    started_at FLOAT NOT NULL, last_heartbeat FLOAT NOT NULL, capabilities JSON,
    PRIMARY KEY (id));
CREATE TABLE frames (id {serial} NOT NULL, job_id INTEGER NOT NULL, frame INTEGER NOT NULL,
    state VARCHAR(16) NOT NULL, attempt INTEGER NOT NULL, lost INTEGER NOT NULL,
    failures INTEGER NOT NULL, worker_id VARCHAR(100), lease_expires FLOAT,
    output TEXT NOT NULL, size BIGINT, sha256 VARCHAR(64), error TEXT, seconds FLOAT,
    progress FLOAT, started_at FLOAT, finished_at FLOAT, PRIMARY KEY (id),
    UNIQUE (job_id, frame), FOREIGN KEY(job_id) REFERENCES jobs (id), UNIQUE (output));
CREATE INDEX frames_by_state ON frames (state, job_id, frame);
CREATE TABLE worker_failures (id {serial} NOT NULL, worker_id VARCHAR(100) NOT NULL,
    job_id INTEGER NOT NULL, failures INTEGER NOT NULL, last_error TEXT NOT NULL,
    blocked_at FLOAT, PRIMARY KEY (id), UNIQUE (worker_id, job_id),
    FOREIGN KEY(job_id) REFERENCES jobs (id));
CREATE INDEX worker_failures_by_job ON worker_failures (job_id);
CREATE TABLE attempts (id {serial} NOT NULL, frame_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL, worker_id VARCHAR(100) NOT NULL, state VARCHAR(16) NOT NULL,
    started_at FLOAT NOT NULL, finished_at FLOAT, error TEXT, log TEXT NOT NULL,
    PRIMARY KEY (id), UNIQUE (frame_id, attempt), FOREIGN KEY(frame_id) REFERENCES frames (id));
CREATE TABLE renders (id {serial} NOT NULL, frame_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL, worker_id VARCHAR(100), rays BIGINT NOT NULL,
    trace_seconds FLOAT NOT NULL, seconds FLOAT NOT NULL, finished_at FLOAT NOT NULL,
    PRIMARY KEY (id), FOREIGN KEY(frame_id) REFERENCES frames (id));
CREATE INDEX renders_by_time ON renders (finished_at);
INSERT INTO jobs (name, scene, scene_path, render, output, priority, paused, canceled,
    created_at) VALUES ('old', 's.usda', '/scenes/s.usda', '{"spp": 4}', '{job}/{frame}.exr',
    5, FALSE, FALSE, 100.0);
INSERT INTO frames (job_id, frame, state, attempt, lost, failures, output, size, sha256,
    seconds, progress, started_at, finished_at) VALUES (1, 1, 'succeeded', 1, 0, 0,
    '1/1.exr', 10, 'ab', 2.0, 1.0, 101.0, 103.0);
INSERT INTO frames (job_id, frame, state, attempt, lost, failures, output)
    VALUES (1, 2, 'queued', 0, 0, 0, '1/2.exr');
INSERT INTO attempts (frame_id, attempt, worker_id, state, started_at, finished_at, log)
    VALUES (1, 1, 'old-worker', 'succeeded', 101.0, 103.0, 'rendered');
INSERT INTO renders (frame_id, attempt, worker_id, rays, trace_seconds, seconds,
    finished_at) VALUES (1, 1, 'old-worker', 1000, 1.0, 2.0, 103.0);
INSERT INTO workers (id, host, pid, state, started_at, last_heartbeat, capabilities)
    VALUES ('old-worker', 'h', 1, 'idle', 100.0, 103.0, '{"device": "cpu"}');
INSERT INTO worker_failures (worker_id, job_id, failures, last_error, blocked_at)
    VALUES ('blocked-worker', 1, 3, 'boom', 102.0)
"""


def test_a_database_made_by_the_store_before_versions_opens_and_keeps_its_jobs(new_url):
    url = new_url("todays")
    engine = sa.create_engine(url)
    serial = "SERIAL" if engine.dialect.name == "postgresql" else "INTEGER"
    with engine.begin() as conn:
        for statement in TODAYS_STORE.replace("{serial}", serial).split(";"):
            conn.exec_driver_sql(statement)
    engine.dispose()
    store = JobStore(url, clock=lambda: NOW)
    # Found at the last legacy version; what came after applied now.
    assert versions(url) == [(m.version, m.name, m.version > len(LEGACY_MARKS))
                             for m in MIGRATIONS]
    assert reflected(url) == fresh_schema(new_url)
    job = store.job(1)
    assert (job.name, job.render, job.priority, job.paused) == ("old", {"spp": 4}, 5, False)
    assert store.frame_counts() == {1: {"succeeded": 1, "queued": 1}}
    assert [(a.worker_id, a.state, a.log) for a in store.attempts_of(1)] == [
        ("old-worker", "succeeded", "rendered")]
    assert store.metrics((1.0, 5.0), window=10.0)["rays_total"] == 1000
    assert [(w["id"], w["capabilities"]) for w in store.list_workers(10 ** 7)] == [
        ("old-worker", {"device": "cpu"})]
    assert store.claim("blocked-worker", 30.0) is None  # its block survived the upgrade
    claim = store.claim("old-worker", 30.0)
    assert (claim.job_id, claim.frame, claim.attempt, claim.output) == (1, 2, 1, "1/2.exr")
    assert store.publish(claim, 10, "cd", 1.0, "log", rays=500, trace_seconds=0.5)
    assert store.frame_counts() == {1: {"succeeded": 2}}
    assert store.job(1).finished_at == NOW
    new_job = store.create_job(_spec())
    assert new_job == 2  # the id sequence carries on
    store.close()


def _spec():
    from service import jobs

    return jobs.JobSpec(scene="s.usda", scene_path="/nowhere/s.usda", name="s", frames=(1,),
                        priority=0, output="{job}/{frame}.exr")


def test_a_database_a_newer_warpshade_migrated_is_refused(new_url, tmp_path):
    url = new_url("newer")
    JobStore(url, clock=lambda: NOW).close()
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(schema_migrations.insert().values(version=LATEST + 1, name="future",
                                                       applied_at=NOW))
    engine.dispose()
    with pytest.raises(ValueError, match=f"^the job store's schema is at version "
                                         f"{LATEST + 1}, newer than this warpshade's "
                                         f"{LATEST}: upgrade warpshade to open it$"):
        JobStore(url, clock=lambda: NOW)
    settings = ServiceSettings(data_dir=tmp_path / "data", database_url=url)
    with pytest.raises(WarpshadeError, match=f"cannot open the job store: the job store's "
                                             f"schema is at version {LATEST + 1}"):
        open_store(settings)
