#!/usr/bin/env bash
# Time to restart over an existing data directory (process start → /ready answers 200) and the
# resident memory right after, for one or more server binaries, alternating so that a noisy
# machine hurts each alike. The machine load (uptime) is printed beside every figure.
#
# Usage: deploy/restart-figures.sh DATA_DIR [ROUNDS] [SERVER_BIN...]
#        (DATA_DIR e.g. load-figures/data after deploy/load-figures.sh; default binary
#        target/release/sa6d-server)
set -euo pipefail

data=${1:?usage: deploy/restart-figures.sh DATA_DIR [ROUNDS] [SERVER_BIN...]}
rounds=${2:-3}
shift $(($# >= 2 ? 2 : 1))
bins=("$@")
((${#bins[@]})) || bins=(target/release/sa6d-server)
grpc_port=${GRPC_PORT:-50171}
http_port=${HTTP_PORT:-18201}

if curl -s -o /dev/null "http://127.0.0.1:$http_port/ready"; then
  echo "port $http_port already serves: stop that server or set HTTP_PORT/GRPC_PORT" >&2
  exit 1
fi
objects=$(find "$data/objects" -name '*.sa6dobj' | wc -l)
echo "# restart over $data ($objects object files, $(du -sm "$data" | cut -f1) MB)"
for ((r = 1; r <= rounds; r++)); do
  for bin in "${bins[@]}"; do
    t0=$(date +%s%N)
    "$bin" --data-dir "$data" --grpc-addr "127.0.0.1:$grpc_port" --http-addr "127.0.0.1:$http_port" \
      >/dev/null 2>&1 &
    pid=$!
    until curl -sf -o /dev/null "http://127.0.0.1:$http_port/ready"; do
      kill -0 "$pid" 2>/dev/null || { echo "$bin exited" >&2; exit 1; }
      sleep 0.02
    done
    t1=$(date +%s%N)
    rss=$(awk '/VmRSS/ {printf "%.1f", $2 / 1024}' "/proc/$pid/status")
    listed=$(curl -sf "http://127.0.0.1:$http_port/v1/objects" | grep -o '"objectId"' | wc -l || true)
    echo "round $r $bin: ready in $(((t1 - t0) / 1000000)) ms, RSS $rss MB, $listed objects listed (load $(uptime | sed 's/.*load average: //'))"
    kill -TERM "$pid"
    wait "$pid" || true
  done
done
