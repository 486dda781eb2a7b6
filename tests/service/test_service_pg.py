"""The job store on many machines at once: concurrent claimers on separate connections (each
its own `JobStore`, as each worker process has) never share a frame and never miss a job's
end; on PostgreSQL leases run on the database's clock, whatever the workers' clocks say; the
`--db` URL; and what the PostgreSQL tests do when there is no PostgreSQL."""
from __future__ import annotations

import random
import threading
import time

import pytest

from service import jobs, testing
from service.settings import ServiceSettings
from service.store import JobStore, open_store
from warpshade.errors import SettingsError, WarpshadeError

TTL = 30.0


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    yield from testing.database_url(request.param)


def store_url(tmp_path, database_url) -> str:
    return database_url or f"sqlite:///{tmp_path / 'jobs.sqlite'}"


def spec(frames: int, output: str = "{job}/{name}.{frame:04d}.exr", priority: int = 0):
    return jobs.JobSpec(scene="s.usda", scene_path="/nowhere/s.usda", name="s",
                        frames=tuple(range(1, frames + 1)), priority=priority, output=output)


def run_threads(count: int, target) -> list[BaseException]:
    errors: list[BaseException] = []

    def guarded(i):
        try:
            target(i)
        except BaseException as error:  # noqa: BLE001 - reported by the test
            errors.append(error)

    threads = [threading.Thread(target=guarded, args=(i,)) for i in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return errors


def test_concurrent_claimers_never_share_a_frame_and_the_last_publish_ends_the_job(
        tmp_path, database_url):
    url = store_url(tmp_path, database_url)
    setup = JobStore(url)
    job_ids = [setup.create_job(spec(40, output=f"{i}/{{frame}}.exr")) for i in range(3)]
    claimed: dict[int, list] = {}
    lock = threading.Lock()
    ready = threading.Barrier(6, timeout=60)  # all claim at once, none while others open
    # Each holds its first frame until all six hold one, so every claimer takes part whatever
    # the scheduler does (on SQLite one thread could otherwise drain the queue alone).
    first_held = threading.Barrier(6, timeout=60)

    def claimer(i):
        store = JobStore(url)  # its own engine and connections: another worker process
        worker = f"w{i}"
        store.register_worker(worker, "host", i)
        ready.wait()
        held = False
        while (claim := store.claim(worker, TTL)) is not None:
            with lock:
                claimed.setdefault(claim.frame_id, []).append((worker, claim.attempt))
            if not held:
                first_held.wait()
                held = True
            assert store.renew(claim, worker, TTL, "log", 0.5)
            assert store.publish(claim, 1, "0" * 64, 0.0, "log")
        store.worker_idle(worker)
        store.close()

    started = time.perf_counter()
    errors = run_threads(6, claimer)
    seconds = time.perf_counter() - started
    assert errors == []
    assert len(claimed) == 120
    assert all(len(c) == 1 and c[0][1] == 1 for c in claimed.values())  # once, attempt 1
    assert len({w for c in claimed.values() for w, _ in c}) == 6
    for job_id in job_ids:
        assert setup.frame_counts([job_id]) == {job_id: {"succeeded": 40}}
        assert setup.job(job_id).finished_at is not None  # the last publish saw it done
    print(f"\n{'postgresql' if database_url else 'sqlite'}: 120 claim+renew+publish by 6 "
          f"concurrent stores in {seconds:.2f}s ({120 / seconds:.0f} frames/s)")
    setup.close()


def test_cancel_retry_sweep_and_publish_at_once_never_deadlock(tmp_path, database_url):
    """Every transaction takes its locks job first, then frames (in id order): a cancel, a
    retry, sweeps and publishes of the same job all at once only wait for each other."""
    url = store_url(tmp_path, database_url)
    clock_store = JobStore(url)
    job_ids = [clock_store.create_job(spec(30, output=f"{i}/{{frame}}.exr")) for i in range(2)]
    stop, admin_done = threading.Event(), threading.Event()
    rng = random.Random(5)

    def worker(i):
        store = JobStore(url)
        name = f"w{i}"
        store.register_worker(name, "host", i)
        while not stop.is_set():
            short = i == 0 and not admin_done.is_set()  # w0's leases expire at once
            claim = store.claim(name, 0.01 if short else TTL)
            if claim is None:
                time.sleep(0.005)
                continue
            if i == 0:
                time.sleep(0.02)
            store.publish(claim, 1, "0" * 64, 0.0, "log")
        store.close()

    def admin(_):
        store = JobStore(url)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            job_id = rng.choice(job_ids)
            rng.choice([store.cancel, store.retry])(job_id)
            store.sweep()
        admin_done.set()
        store.close()

    worker_errors: list = []
    workers = threading.Thread(target=lambda: worker_errors.extend(run_threads(4, worker)))
    workers.start()
    admin_errors = run_threads(1, admin)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # let the workers finish what the last retry queued
        counts = clock_store.frame_counts(job_ids)
        if all(counts.get(j) == {"succeeded": 30} for j in job_ids):
            break
        for job_id in job_ids:  # what the last cancel, or w0's lost leases, left
            clock_store.retry(job_id)
        time.sleep(0.05)
    stop.set()
    workers.join(timeout=60)
    assert admin_errors == [] and worker_errors == []
    for job_id in job_ids:
        assert clock_store.frame_counts([job_id]) == {job_id: {"succeeded": 30}}
        assert clock_store.job(job_id).finished_at is not None
    clock_store.close()


def test_leases_run_on_the_database_clock_whatever_the_workers_clocks_say(monkeypatch):
    """Two machines whose clocks are an hour apart: the lease one takes is not expired for
    the other, and the times recorded are the database server's."""
    db = testing.database()
    url = db.new_schema()
    try:
        honest = JobStore(url)
        job_id = honest.create_job(spec(2))
        claim = honest.claim("honest", TTL)
        server_now = honest.now()
        assert honest.db_clock and abs(claim.lease_expires - (server_now + TTL)) < 5
        real_time = time.time
        monkeypatch.setattr(time, "time", lambda: real_time() + 3600)
        skewed = JobStore(url)  # a machine whose clock is an hour ahead
        assert skewed.db_clock and skewed.clock() - real_time() > 3000
        assert skewed.sweep() == []  # honest's lease has not expired on the database
        other = skewed.claim("skewed", TTL)
        assert other.frame == 2 and abs(other.lease_expires - (server_now + TTL)) < 5
        assert honest.frame(job_id, 1).state == "running"
        assert abs(skewed.now() - server_now) < 5
        monkeypatch.undo()
        honest.close()
        skewed.close()
    finally:
        db.drop_schema(url)


def test_database_urls(tmp_path):
    settings = ServiceSettings(data_dir=tmp_path, database_url="postgresql://u:pw@db:5432/farm")
    assert settings.db_url == "postgresql+psycopg://u:pw@db:5432/farm"
    assert ServiceSettings(data_dir=tmp_path, database_url="postgres://db/farm").db_url == \
        "postgresql+psycopg://db/farm"
    assert ServiceSettings(data_dir=tmp_path).db_url == f"sqlite:///{tmp_path / 'jobs.sqlite'}"
    with pytest.raises(SettingsError, match=r"database_url: mysql://u:\*\*\*@db/farm is "
                                            "neither SQLite nor PostgreSQL"):
        ServiceSettings(data_dir=tmp_path, database_url="mysql://u:secret@db/farm")


def test_an_unreachable_database_is_one_line_without_its_password(tmp_path):
    settings = ServiceSettings(data_dir=tmp_path,
                               database_url="postgresql://u:secret@127.0.0.1:1/farm")
    with pytest.raises(WarpshadeError) as error:
        open_store(settings)
    message = str(error.value)
    assert message.startswith("--db postgresql+psycopg://u:***@127.0.0.1:1/farm: cannot open "
                              "the job store: ")
    assert "secret" not in message and "\n" not in message


def test_postgresql_tests_fail_in_ci_and_skip_elsewhere_when_it_is_unreachable(monkeypatch):
    monkeypatch.setattr(testing, "_database", None)
    monkeypatch.setattr(testing, "_unreachable", None)
    monkeypatch.setenv(testing.DSN_ENV, "postgresql://postgres@127.0.0.1:1/postgres")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="unreachable.*CI=true"):
        testing.database()
    monkeypatch.delenv("CI")
    with pytest.raises(pytest.skip.Exception, match="unreachable"):
        testing.database()
