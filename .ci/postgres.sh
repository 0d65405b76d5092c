#!/usr/bin/env bash
# Start the local PostgreSQL server (Debian's `postgresql` package, installed by `make setup`)
# for the store tests, make sure the test role exists, and print the admin URL the tests use
# (FIELDCAL_TEST_PG_URL). Idempotent: a running server is left as it is.
set -euo pipefail
# Only the URL goes to stdout: pg_ctlcluster prints notices there ("Removed stale pid file.").
# (No extra descriptor is opened for it: the server would inherit it and hold $(...) open.)
{
as_postgres() { if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else sudo -u postgres "$@"; fi; }
SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
if ! pg_lsclusters -h 2>/dev/null | grep -q .; then
  ver=$(ls /usr/lib/postgresql | sort -V | tail -1)
  $SUDO pg_createcluster "$ver" main >/dev/null
fi
read -r ver name port status _ < <(pg_lsclusters -h | head -1)
if [ "$status" != online ]; then
  # A server started some other way answers even when the cluster reads as down; the wait
  # below decides.
  $SUDO pg_ctlcluster "$ver" "$name" start || echo "pg_ctlcluster $ver $name start failed; waiting for a server on port $port anyway"
fi
answers=no
for _ in $(seq 1 100); do
  if as_postgres psql -p "$port" -Atqc 'select 1' >/dev/null 2>&1; then answers=yes; break; fi
  sleep 0.2
done
if [ "$answers" != yes ]; then
  echo "no PostgreSQL server answers on port $port (cluster $ver/$name); see /var/log/postgresql/"
  exit 1
fi
as_postgres psql -p "$port" -v ON_ERROR_STOP=1 -Atqc \
  "DO \$\$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'fieldcal') THEN CREATE ROLE fieldcal LOGIN SUPERUSER PASSWORD 'fieldcal'; END IF; END \$\$;" >/dev/null
} >&2
echo "postgres://fieldcal:fieldcal@127.0.0.1:$port/postgres"
