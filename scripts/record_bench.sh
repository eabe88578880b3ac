#!/usr/bin/env bash
# What `serve --record` costs (docs/BENCHMARKS.md, issue 18): the same load with and
# without recording, alternated, and the MCAP bytes a robot makes per minute.
#   scripts/record_bench.sh [ROBOTS] [RATE_HZ] [SECONDS] [ROUNDS] [--png]
# Prints one `stereonav load --json` line per run and the recordings' sizes.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN_DIR:-target/release}
ROBOTS=${1:-1}
RATE=${2:-5}
SECONDS_EACH=${3:-30}
ROUNDS=${4:-2}
PNG=${5:-}
OUT=$(mktemp -d)
pid=""
cleanup() { [ -n "$pid" ] && kill "$pid" 2>/dev/null; wait 2>/dev/null || true; }
trap cleanup EXIT

run() { # run LABEL [serve flags]
  local label=$1; shift
  "$BIN/stereonav" serve --no-zenoh --workers 2 --grpc-addr 127.0.0.1:51200 \
    --http-addr 127.0.0.1:8290 "$@" 2>"$OUT/$label.log" &
  pid=$!
  sleep 2
  echo "$label: $("$BIN/stereonav-tools" load --server http://127.0.0.1:51200 --json \
    --robots "$ROBOTS" --rate "$RATE" --seconds "$SECONDS_EACH" --server-pid "$pid" $PNG)"
  kill -TERM "$pid"; wait "$pid" || true; pid=""
}

for round in $(seq "$ROUNDS"); do
  run "plain-$round"
  rm -rf "$OUT/rec"
  run "record-$round" --record "$OUT/rec"
  for f in "$OUT"/rec/*.mcap; do
    bytes=$(stat -c %s "$f")
    echo "recording $(basename "$f"): $bytes bytes, $((bytes * 60 / SECONDS_EACH / 1000000)) MB per minute"
  done
done
