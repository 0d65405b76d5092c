#!/usr/bin/env bash
# The API load benchmark (`make bench-api`): wrk (Debian) on 127.0.0.1 against `fieldcal serve`
# holding the DTU tables and a recording, for SQLite and (when FIELDCAL_TEST_PG_URL is set, as
# make bench-api sets it) PostgreSQL:
#   - 200 concurrent clients on GET /v1/robots/ROBOT/calibration, without and with
#     If-None-Match (the robots' poll: 304);
#   - 20 concurrent uploads of a recording (streamed, hashed, found already stored: 200).
# Prints p50, p99, requests/s and errors per case; exits 1 when a case had errors or a GET case
# had p99 >= 50 ms (the goal). Usage: .ci/bench-api.sh BIN [SECONDS]
set -euo pipefail
bin=$(realpath "$1")
seconds=${2:-10}
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
token=bench-token-0123456789
recording="$root/fuzz/corpus/mcap_reader/laser_box.mcap"
failed=0

cat > "$work/upload.lua" <<EOF
local f = assert(io.open("$recording", "rb"))
wrk.method = "POST"
wrk.body = f:read("*all")
f:close()
wrk.headers["Authorization"] = "Bearer $token"
wrk.headers["Content-Type"] = "application/octet-stream"
EOF

# Percentile in ms from wrk --latency output ("50%  1.23ms").
pct() { awk -v p="$1" '$1 == p { v = $2; if (v ~ /us$/) { sub(/us$/, "", v); v /= 1000 } else if (v ~ /ms$/) { sub(/ms$/, "", v) } else if (v ~ /s$/) { sub(/s$/, "", v); v *= 1000 }; printf "%.2f", v }' "$2"; }

run_case() { # store name, case name, connections, wrk args...
  local store=$1 name=$2 conns=$3; shift 3
  local out="$work/$store-${name//[^A-Za-z0-9]/_}.txt"
  wrk -t2 -c"$conns" -d"${seconds}s" --latency --timeout 10s "$@" > "$out"
  local p50 p99 rps non2xx sock
  p50=$(pct 50% "$out"); p99=$(pct 99% "$out")
  rps=$(awk '/Requests\/sec/ { print $2 }' "$out")
  non2xx=$(awk '/Non-2xx or 3xx responses/ { print $5 }' "$out"); non2xx=${non2xx:-0}
  sock=$(awk '/Socket errors/ { gsub(",", ""); print $4 + $6 + $8 + $10 }' "$out"); sock=${sock:-0}
  local errors=$((non2xx + sock))
  printf '%-10s %-34s %4d clients  p50 %8s ms  p99 %8s ms  %9s req/s  %d errors\n' \
    "$store" "$name" "$conns" "$p50" "$p99" "$rps" "$errors"
  if [ "$errors" -ne 0 ]; then failed=1; fi
  if [[ $name == GET* ]] && awk -v p="$p99" 'BEGIN { exit !(p >= 50) }'; then
    echo "  p99 ${p99} ms is not below the 50 ms goal"; failed=1
  fi
}

bench_store() { # label, database url ("" for SQLite)
  local label=$1 url=$2 data="$work/data-$1"
  local env=(env FIELDCAL_TOKEN=$token)
  [ -n "$url" ] && env+=(DATABASE_URL="$url")
  "${env[@]}" "$bin" ingest --data "$data" "$recording" "$root"/datasets/measured/dtu_odometry_straight.csv \
    "$root"/datasets/measured/dtu_initial_pose_*.csv > /dev/null 2>&1
  "${env[@]}" "$bin" reanalyze --data "$data" > /dev/null 2>&1
  "${env[@]}" "$bin" serve --data "$data" --listen 127.0.0.1:0 --schedule off 2> "$work/serve-$label.log" &
  local base=""
  for _ in $(seq 100); do
    base=$(sed -n 's/^fieldcal service on \(http[^ ]*\).*/\1/p' "$work/serve-$label.log")
    [ -n "$base" ] && break
    sleep 0.1
  done
  [ -n "$base" ] || { cat "$work/serve-$label.log"; exit 1; }
  local cal="$base/v1/robots/dtu_field_robot/calibration"
  local etag
  etag=$(curl -s -D - -o /dev/null "$cal" | awk 'tolower($1) == "etag:" { sub(/\r$/, "", $2); print $2 }')
  [ -n "$etag" ] || { echo "no ETag from $cal"; exit 1; }
  run_case "$label" "GET calibration" 200 "$cal"
  run_case "$label" "GET calibration If-None-Match (304)" 200 -H "If-None-Match: $etag" "$cal"
  run_case "$label" "POST /v1/recordings (already stored)" 20 -s "$work/upload.lua" "$base/v1/recordings"
  kill %% 2>/dev/null || true
  wait 2>/dev/null || true
}

echo "fieldcal API load, ${seconds} s per case, wrk on 127.0.0.1, $(nproc) cores, binary $bin"
bench_store sqlite ""
if [ -n "${FIELDCAL_TEST_PG_URL:-}" ]; then
  db="fieldcal_bench_$$"
  psql "$FIELDCAL_TEST_PG_URL" -q -c "CREATE DATABASE $db" > /dev/null
  bench_store postgresql "${FIELDCAL_TEST_PG_URL%/*}/$db"
  psql "$FIELDCAL_TEST_PG_URL" -q -c "DROP DATABASE IF EXISTS $db WITH (FORCE)" > /dev/null
fi
exit $failed
