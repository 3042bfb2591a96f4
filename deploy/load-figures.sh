#!/usr/bin/env bash
# Load figures of the real SA6D engine behind `sa6d-server` on loopback, in one command:
#   - `sa6d load` at 1, 2, 4 and 8 concurrent clients (throughput, p99, refused share), one
#     registered object, then `sa6d load --stream` at the same levels (one EstimateStream per
#     client: frames per second in total and per stream, per-frame p50/p99);
#   - resident memory (VmRSS from /proc) with 100 registered objects;
#   - time to restart with 100 objects (process start → /ready answers 200), and RSS after it.
# The machine load (uptime) is recorded beside every figure: a shared machine is noisy.
#
# Usage: deploy/load-figures.sh [OUT_DIR]      (from the repository root; release build first:
#        cargo build --release -p sa6d -p sa6d-cli)
# Knobs (env): DURATION_S (60), LEVELS ("1 2 4 8"), OBJECTS (100), SEEDS ("2 3"), REFS (20),
#              GRPC_PORT (50151), HTTP_PORT (18181), SA6D_CACHE_DIR (models), SERVER_FLAGS.
set -euo pipefail

out=${1:-load-figures}
duration=${DURATION_S:-60}
levels=${LEVELS:-"1 2 4 8"}
n_objects=${OBJECTS:-100}
seeds=${SEEDS:-"2 3"}
refs=${REFS:-20}
grpc_port=${GRPC_PORT:-50151}
http_port=${HTTP_PORT:-18181}
bin=${BIN_DIR:-target/release}
server_flags=${SERVER_FLAGS:-}

mkdir -p "$out"
report="$out/figures.txt"
: >"$report"
log() { echo "$*" | tee -a "$report"; }
load_avg() { uptime | sed 's/.*load average: //'; }

for b in sa6d sa6d-server; do
  [[ -x "$bin/$b" ]] || { echo "missing $bin/$b: cargo build --release -p sa6d -p sa6d-cli" >&2; exit 1; }
done

# Generated datasets (deterministic; kept between runs).
for s in $seeds; do
  if [[ ! -f "$out/synth-$s/synth_info.json" ]]; then
    "$bin/sa6d" synth --out "$out/synth-$s" --seed "$s" --objects 8 --refs "$refs" --tests 10 \
      >"$out/synth-$s.log" 2>&1
  fi
done
first_seed=${seeds%% *}

data="$out/data"
rm -rf "$data"
server_pid=
stop_server() {
  if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2>/dev/null; then
    kill -TERM "$server_pid"
    wait "$server_pid" || true
  fi
  server_pid=
}
trap stop_server EXIT

# Starts the server; sets server_pid and ready_ms (spawn → /ready = 200).
start_server() {
  local t0 t1
  t0=$(date +%s%N)
  # shellcheck disable=SC2086
  "$bin/sa6d-server" --data-dir "$data" --grpc-addr "127.0.0.1:$grpc_port" \
    --http-addr "127.0.0.1:$http_port" $server_flags >>"$out/server.log" 2>&1 &
  server_pid=$!
  for _ in $(seq 1 6000); do
    if curl -sf -o /dev/null "http://127.0.0.1:$http_port/ready"; then
      t1=$(date +%s%N)
      ready_ms=$(((t1 - t0) / 1000000))
      return 0
    fi
    kill -0 "$server_pid" 2>/dev/null || { echo "server exited, see $out/server.log" >&2; return 1; }
    sleep 0.02
  done
  echo "server not ready after 120 s" >&2
  return 1
}
rss_mb() { awk '/VmRSS/ {printf "%.1f", $2 / 1024}' "/proc/$server_pid/status"; }
url="http://127.0.0.1:$grpc_port"

if curl -s -o /dev/null "http://127.0.0.1:$http_port/ready"; then
  echo "port $http_port already serves: stop that server or set HTTP_PORT/GRPC_PORT" >&2
  exit 1
fi
log "# sa6d load figures $(date -u +%FT%TZ), $(nproc) cores, server flags: ${server_flags:-defaults}"
start_server
log "empty start: ready in ${ready_ms} ms, RSS $(rss_mb) MB (load $(load_avg))"

"$bin/sa6d" register --server "$url" --dataset "$out/synth-$first_seed" \
  --object 1 --refs "$refs" --id load_obj >>"$out/register.log" 2>&1
log "registered load_obj (synth seed $first_seed, object 1, $refs refs): $(tail -n1 "$out/register.log")"
log "RSS with 1 object: $(rss_mb) MB"

for n in $levels; do
  before=$(load_avg)
  "$bin/sa6d" load --server "$url" --object load_obj --concurrency "$n" --duration "$duration" \
    --dataset "$out/synth-$first_seed" --split test --scene 1 --frames 10 --quiet \
    >"$out/load-c$n.txt" 2>&1
  log "concurrency=$n: $(tail -n1 "$out/load-c$n.txt") | $(grep '^latency_ms' "$out/load-c$n.txt") (load before: $before; after: $(load_avg))"
done
for n in $levels; do
  before=$(load_avg)
  "$bin/sa6d" load --server "$url" --object load_obj --concurrency "$n" --duration "$duration" \
    --dataset "$out/synth-$first_seed" --split test --scene 1 --frames 10 --quiet --stream \
    >"$out/load-stream-c$n.txt" 2>&1
  log "stream concurrency=$n: $(tail -n1 "$out/load-stream-c$n.txt") | $(grep '^answers' "$out/load-stream-c$n.txt") (load before: $before; after: $(load_avg))"
done

# Up to $n_objects registered objects: every target of every seed, repeated with other draws.
count=1
round=0
reg_t0=$(date +%s%N)
while ((count < n_objects)); do
  for s in $seeds; do
    for o in 1 2 3 4 5 6 7 8; do
      ((count < n_objects)) || break 2
      "$bin/sa6d" register --server "$url" --dataset "$out/synth-$s" \
        --object "$o" --refs "$refs" --seed "$round" --id "s${s}_o${o}_r${round}" \
        >>"$out/register.log" 2>&1
      count=$((count + 1))
    done
  done
  round=$((round + 1))
done
reg_t1=$(date +%s%N)
objects=$(curl -sf "http://127.0.0.1:$http_port/v1/objects" | grep -o '"objectId"' | wc -l || true)
log "registered $count objects in $(((reg_t1 - reg_t0) / 1000000)) ms (server lists $objects); RSS $(rss_mb) MB (load $(load_avg))"
du_kb=$(du -sk "$data" | cut -f1)
log "data dir: $((du_kb / 1024)) MB for $count objects"

stop_server
start_server
log "restart with $count objects: ready in ${ready_ms} ms, RSS $(rss_mb) MB (load $(load_avg))"
objects=$(curl -sf "http://127.0.0.1:$http_port/v1/objects" | grep -o '"objectId"' | wc -l || true)
log "after restart the server lists $objects objects"
stop_server
echo "figures: $report"
