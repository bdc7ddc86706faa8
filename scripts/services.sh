#!/usr/bin/env bash
# Install (Debian packages) and start the PostgreSQL and Redis servers the test suite uses, on loopback
# ports of their own, with data under ${LEAFGROW_SERVICES_DIR:-/tmp/leafgrow-services}. Idempotent.
# Prints the URLs to export: LEAFGROW_TEST_POSTGRES_URL and LEAFGROW_TEST_REDIS_URL.
set -euo pipefail
DIR=${LEAFGROW_SERVICES_DIR:-/tmp/leafgrow-services}
PG_PORT=${LEAFGROW_PG_PORT:-55432}
REDIS_PORT=${LEAFGROW_REDIS_PORT:-56379}
mkdir -p "$DIR"

need=()
command -v redis-server >/dev/null 2>&1 || need+=(redis-server)
ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || need+=(postgresql)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then echo "missing ${need[*]}: install them (apt-get install ${need[*]})" >&2; exit 1; fi
  echo "installing ${need[*]} (apt-get)" >&2
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
PGBIN=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)

# PostgreSQL refuses to run as root: run it as the 'postgres' user (created by the Debian package).
run_pg() { if [ "$(id -u)" = 0 ]; then su postgres -s /bin/bash -c "$*"; else bash -c "$*"; fi; }
PGDATA="$DIR/pg"
if [ ! -s "$PGDATA/PG_VERSION" ]; then
  mkdir -p "$PGDATA"; [ "$(id -u)" = 0 ] && chown postgres:postgres "$DIR" "$PGDATA"
  chmod 700 "$PGDATA"
  run_pg "$PGBIN/initdb -D '$PGDATA' -A trust -U postgres -E UTF8 >'$DIR/initdb.log' 2>&1"
fi
if ! run_pg "$PGBIN/pg_ctl -D '$PGDATA' status" >/dev/null 2>&1; then
  [ "$(id -u)" = 0 ] && chown postgres:postgres "$DIR"
  run_pg "$PGBIN/pg_ctl -D '$PGDATA' -w -t 60 -l '$DIR/pg.log' -o \"-p $PG_PORT -k '$DIR' -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=200\" start" >/dev/null
fi

if ! redis-cli -p "$REDIS_PORT" ping >/dev/null 2>&1; then
  redis-server --port "$REDIS_PORT" --bind 127.0.0.1 --daemonize yes --dir "$DIR" \
    --logfile "$DIR/redis.log" --save "" --appendonly no >/dev/null
  for _ in $(seq 50); do redis-cli -p "$REDIS_PORT" ping >/dev/null 2>&1 && break; sleep 0.1; done
fi
echo "export LEAFGROW_TEST_POSTGRES_URL=postgresql+psycopg://postgres@127.0.0.1:$PG_PORT/postgres"
echo "export LEAFGROW_TEST_REDIS_URL=redis://127.0.0.1:$REDIS_PORT/0"
