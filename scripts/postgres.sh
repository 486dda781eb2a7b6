#!/usr/bin/env bash
# Make sure the PostgreSQL that the service's tests use answers at $WARPSHADE_TEST_DSN
# (default postgresql+psycopg://postgres@127.0.0.1:5432/postgres): start the local cluster
# if it is not running, install Debian's postgresql first if there is none, and on a fresh
# install let the postgres role in from 127.0.0.1 without a password (trust, loopback only:
# a test machine's setup). Does nothing to a server that already answers.
set -euo pipefail
dsn="${WARPSHADE_TEST_DSN:-postgresql+psycopg://postgres@127.0.0.1:5432/postgres}"
libpq="${dsn/+psycopg/}"   # psql takes the libpq URL

answers() { command -v psql >/dev/null && psql "$libpq" -qtAc 'SELECT 1' >/dev/null 2>&1; }

if answers; then
  echo "postgres.sh: PostgreSQL answers at ${libpq%%\?*}"
  exit 0
fi
if ! command -v pg_ctlcluster >/dev/null || [ -z "$(ls /etc/postgresql 2>/dev/null)" ]; then
  echo "postgres.sh: installing postgresql (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q >/dev/null
  apt-get install -y -q postgresql >/dev/null
fi
version="$(ls /etc/postgresql | sort -V | tail -n 1)"
if [ -z "$(ls /etc/postgresql/"$version" 2>/dev/null)" ]; then
  pg_createcluster "$version" main
fi
if ! pg_lsclusters -h | awk -v v="$version" '$1 == v && $2 == "main" && $4 == "online"' | grep -q .; then
  echo "postgres.sh: starting cluster $version/main"
  pg_ctlcluster --skip-systemctl-redirect "$version" main start
fi
for _ in $(seq 1 30); do
  pg_isready -q -h 127.0.0.1 -p 5432 && break
  sleep 1
done
if ! answers; then
  hba="$(runuser -u postgres -- psql -qtAc 'SHOW hba_file')"
  if ! grep -q '^host all postgres 127.0.0.1/32 trust' "$hba"; then
    echo "postgres.sh: letting postgres in from 127.0.0.1 without a password ($hba)"
    sed -i '1i host all postgres 127.0.0.1/32 trust' "$hba"
    pg_ctlcluster --skip-systemctl-redirect "$version" main reload
  fi
fi
if answers; then
  echo "postgres.sh: PostgreSQL answers at ${libpq%%\?*}"
else
  echo "postgres.sh: PostgreSQL does not answer at ${libpq%%\?*}" >&2
  exit 1
fi
