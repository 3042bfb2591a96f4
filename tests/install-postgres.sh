#!/usr/bin/env bash
# Makes the PostgreSQL server binaries (initdb, postgres, pg_ctl) available to the tests, which
# start throwaway clusters of their own (tests/postgres.rs). Does nothing when they are present;
# as root it installs Debian's `postgresql` package; otherwise it says how and exits 0, so that
# only the tests that need a database fail (or skip outside CI).
set -euo pipefail

have_server_bins() {
    local dir
    # PATH first, then the version directories that Debian's packages use, then pg_config.
    if command -v initdb >/dev/null && command -v postgres >/dev/null && command -v pg_ctl >/dev/null; then
        return 0
    fi
    for dir in /usr/lib/postgresql/*/bin "$(pg_config --bindir 2>/dev/null || true)"; do
        if [ -n "$dir" ] && [ -x "$dir/initdb" ] && [ -x "$dir/postgres" ] && [ -x "$dir/pg_ctl" ]; then
            return 0
        fi
    done
    return 1
}

if have_server_bins; then
    exit 0
fi

if [ "$(id -u)" -ne 0 ]; then
    echo "install-postgres: the PostgreSQL server binaries (initdb, postgres, pg_ctl) are missing." >&2
    echo "install-postgres: install them as root, e.g. \`apt-get install postgresql\` on Debian;" >&2
    echo "install-postgres: the tests that need a database skip (or fail under CI / SA6D_REQUIRE_POSTGRES)." >&2
    exit 0
fi

echo "install-postgres: installing the postgresql package (apt-get)"
# The tests run their own clusters: no system cluster is created, so none is started either.
mkdir -p /etc/postgresql-common/createcluster.d
echo "create_main_cluster = false" >/etc/postgresql-common/createcluster.d/sa6d-no-main-cluster.conf
log=$(mktemp)
export DEBIAN_FRONTEND=noninteractive
if ! { apt-get -qq update && apt-get -qq install -y --no-install-recommends postgresql; } >"$log" 2>&1; then
    echo "install-postgres: apt-get failed; its output ends with:" >&2
    tail -n 30 "$log" >&2
    rm -f "$log"
    exit 1
fi
rm -f "$log"

if ! have_server_bins; then
    echo "install-postgres: postgresql installed, but initdb/postgres/pg_ctl are still not found" >&2
    exit 1
fi
echo "install-postgres: done ($(ls -d /usr/lib/postgresql/*/bin | tr '\n' ' '))"
