#!/usr/bin/env bash
# PostgreSQL for the store's tests (issue 18 §4): a throw-away cluster from Debian's package on
# a unix socket in a temp dir (no TCP port), started before `cargo test` so that the store
# suite (server/tests/store.rs), the two-servers test (server/tests/postgres.rs) and the
# end-to-end test of `shearflow up --database` (tests/tests/postgres.rs) run against it as
# well as against SQLite.
#
# Usage (what .ci/run does):
#   eval "$(bash .ci/postgres.sh start)"   # installs postgresql when missing (as root),
#                                          # prints the exports of SHEARFLOW_TEST_POSTGRES
#                                          # (the URL the tests read) and SHEARFLOW_CI_PGDIR
#   bash .ci/postgres.sh stop              # stops the cluster and removes its folder
#
# As root the cluster runs as the `postgres` user (initdb refuses root); otherwise as the
# caller, with PostgreSQL's binaries already installed. fsync is off: the tests need no
# durability across a crash of the machine, and it keeps the suite fast on 2 cores.
set -euo pipefail

pg_bin() {
    local dir
    dir="$(ls -d /usr/lib/postgresql/*/bin 2> /dev/null | sort -V | tail -n 1)"
    [ -n "$dir" ] && [ -x "$dir/initdb" ] && echo "$dir"
}

as_owner() {
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}

case "${1:-}" in
start)
    if ! BIN="$(pg_bin)"; then
        [ "$(id -u)" = 0 ] || { echo "postgres: not installed, and installing needs root" >&2; exit 1; }
        DEBIAN_FRONTEND=noninteractive apt-get update -qq >&2
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >&2
        BIN="$(pg_bin)"
    fi
    DIR="$(mktemp -d /tmp/shearflow-pg.XXXXXX)"
    chmod 755 "$DIR"
    mkdir -p "$DIR/data" "$DIR/sock"
    [ "$(id -u)" = 0 ] && chown -R postgres:postgres "$DIR"
    as_owner "$BIN/initdb" -D "$DIR/data" -U postgres --auth=trust --encoding=UTF8 \
        --locale=C > "$DIR/initdb.log" 2>&1 ||
        { cat "$DIR/initdb.log" >&2; exit 1; }
    as_owner "$BIN/pg_ctl" -D "$DIR/data" -l "$DIR/server.log" -w -t 60 \
        -o "-c listen_addresses='' -k $DIR/sock -c fsync=off -c synchronous_commit=off \
            -c full_page_writes=off -c max_connections=200" start > /dev/null ||
        { cat "$DIR/server.log" >&2; exit 1; }
    echo "postgres: $("$BIN/postgres" --version) on $DIR/sock" >&2
    echo "export SHEARFLOW_CI_PGDIR='$DIR'"
    echo "export SHEARFLOW_TEST_POSTGRES='postgresql:///postgres?host=$DIR/sock&user=postgres'"
    ;;
stop)
    DIR="${SHEARFLOW_CI_PGDIR:?postgres: SHEARFLOW_CI_PGDIR is unset (start it first)}"
    BIN="$(pg_bin)"
    as_owner "$BIN/pg_ctl" -D "$DIR/data" -m fast -w stop > /dev/null || true
    rm -rf "$DIR"
    ;;
*)
    echo "usage: $0 start|stop" >&2
    exit 2
    ;;
esac
