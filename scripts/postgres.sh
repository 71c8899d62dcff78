#!/usr/bin/env bash
# Sourced by scripts/test.sh: starts a throwaway PostgreSQL cluster on a free loopback port and
# exports DASHPOSE_TEST_POSTGRES_URL; the cluster is stopped and removed on exit.
# initdb refuses to run as root, so the cluster belongs to the `postgres` system user.
PG_BIN=/usr/lib/postgresql/15/bin
PG_USER=postgres
id "$PG_USER" >/dev/null 2>&1 || useradd --system --no-create-home "$PG_USER"
PG_DIR=$(mktemp -d /tmp/dashpose-pg.XXXXXX)
chown "$PG_USER" "$PG_DIR"
PG_PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
as_pg() { if [ "$(id -u)" = 0 ]; then runuser -u "$PG_USER" -- "$@"; else "$@"; fi; }
as_pg "$PG_BIN/initdb" -D "$PG_DIR/data" -U dashpose --auth=trust -E UTF8 >/dev/null
as_pg "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -l "$PG_DIR/log" -w \
  -o "-p $PG_PORT -k $PG_DIR -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=200" start >/dev/null
stop_postgres() { as_pg "$PG_BIN/pg_ctl" -D "$PG_DIR/data" -m immediate stop >/dev/null 2>&1 || true; rm -rf "$PG_DIR"; }
trap stop_postgres EXIT
export DASHPOSE_TEST_POSTGRES_URL="postgres://dashpose@127.0.0.1:$PG_PORT/postgres"
echo "postgres: throwaway cluster at $DASHPOSE_TEST_POSTGRES_URL" >&2
