#!/usr/bin/env bash
# Install warpshade with the job service's and the tests' dependencies (the service and test
# extras) into .venv and run the whole suite (slow cases included). pytest exits 5 when it
# collects no tests; that is a failure here too.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[service,test]'
# The suite's renders are small: they use the quick compile tier (docs/performance.md).
.venv/bin/warpshade warmup --tier quick
# The service's tests also run on PostgreSQL (a fresh database per run): start it if needed.
export WARPSHADE_TEST_DSN="${WARPSHADE_TEST_DSN:-postgresql+psycopg://postgres@127.0.0.1:5432/postgres}"
bash scripts/postgres.sh || echo "PostgreSQL could not be started: its tests will fail" >&2
# The dashboard's test drives Debian's chromium headless: install it if needed.
bash scripts/chromium.sh || echo "chromium could not be installed: the dashboard test will fail" >&2
set +e
.venv/bin/python -m pytest -q -ra "$@"
status=$?
set -e
if [ "$status" -eq 5 ]; then
  echo "no tests were collected: failing" >&2
  exit 1
fi
exit "$status"
