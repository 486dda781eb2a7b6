"""The API as its schema says, checked by a third-party fuzzer: schemathesis runs every phase
(examples, coverage, fuzzing, stateful) against a real `warpshade serve` from its own
/openapi.json, with the checks `not_a_server_error` and `response_schema_conformance`, on
SQLite and on PostgreSQL: once with a fixed seed and no token (the same-origin rules apply),
once with a seed drawn for this run (printed, to replay a failure) and a token. Each run is
bounded (examples per operation, a time budget); none may find a 500 or an answer its schema
does not describe."""
from __future__ import annotations

import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service import testing
from test_service_process import Serve

FIXED_SEED = 14
EXAMPLES = 12          # test cases per operation and phase
BUDGET_S = 45          # schemathesis's --max-time for one run
TOKEN = "schemathesis-token-0123456789"
SCHEMATHESIS = Path(sys.executable).with_name("st")

pytestmark = pytest.mark.slow


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    yield from testing.database_url(request.param)


@pytest.mark.parametrize("seed, token", [(FIXED_SEED, None),
                                         (random.randrange(1 << 31), TOKEN)],
                         ids=["fixed-seed-no-token", "random-seed-token"])
def test_schemathesis_finds_no_server_error_and_no_schema_violation(
        tmp_path, database_url, seed, token):
    if not SCHEMATHESIS.exists() and shutil.which("st") is None:
        pytest.skip("schemathesis is not installed: pip install -e '.[test]'")
    server = Serve(tmp_path / "data", workers=0, database_url=database_url,
                   env={"WARPSHADE_TOKEN": token or ""})
    # With a token, every request carries it (schemathesis generates no credentials of its own).
    auth = ["-H", f"Authorization: Bearer {token}",
            "--generation-with-security-parameters", "false"] if token else []
    try:
        run = subprocess.run(
            [str(SCHEMATHESIS if SCHEMATHESIS.exists() else shutil.which("st")), "run",
             f"{server.url}/openapi.json", "--checks",
             "not_a_server_error,response_schema_conformance",
             "--phases", "examples,coverage,fuzzing,stateful", "--max-examples", str(EXAMPLES),
             "--seed", str(seed), "--max-time", str(BUDGET_S), "--workers", "1",
             "--generation-database", "none", "--no-color", "--request-timeout", "30", *auth],
            capture_output=True, text=True, timeout=BUDGET_S + 120, cwd=tmp_path)
    finally:
        server.stop()
    summary = run.stdout[run.stdout.rfind("SUMMARY"):]
    print(f"\nschemathesis --seed {seed}:\n{summary}")
    failures = re.findall(r"❌ (ST\d+ [^:\n]+): (\d+)", summary)
    assert run.returncode == 0 and not failures, (
        f"schemathesis --seed {seed} found {failures or 'errors'}:\n{run.stdout[-6000:]}\n"
        f"{run.stderr[-2000:]}\nserve's log:\n{server.log()[-4000:]}")
    assert re.search(r"Tested: 16\b", summary), summary  # every operation was reached
