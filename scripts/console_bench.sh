#!/usr/bin/env bash
# What a watching web console costs the service (docs/BENCHMARKS.md, issue 18): the same
# load without a console and with one watching, alternated. The watcher does what the
# page does: it reads /v1/console/events and fetches each announced picture.
#   scripts/console_bench.sh [ROBOTS] [RATE_HZ] [SECONDS] [ROUNDS]
# Prints one `stereonav load --json` line per run and the pictures the watcher got.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN_DIR:-target/release}
ROBOTS=${1:-1}
RATE=${2:-5}
SECONDS_EACH=${3:-20}
ROUNDS=${4:-2}
OUT=$(mktemp -d)
pid=""
watcher=""
cleanup() {
  [ -n "$pid" ] && kill "$pid" 2>/dev/null
  [ -n "$watcher" ] && kill "$watcher" 2>/dev/null
  wait 2>/dev/null || true
  rm -rf "$OUT"
}
trap cleanup EXIT

watch_console() { # prints the pictures fetched when killed
  exec python3 -u - "$1" <<'PY'
import json, signal, sys, urllib.request
base = sys.argv[1]
got, size = 0, 0
def done(*_):
    print(f"watcher: {got} pictures fetched, {size // max(got, 1)} bytes each")
    sys.exit(0)
signal.signal(signal.SIGTERM, done)
event = None
with urllib.request.urlopen(base + "/v1/console/events") as stream:
    for raw in stream:
        line = raw.decode().rstrip("\n")
        if line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:") and event == "view":
            robot = json.loads(line[5:])["robot_id"]
            with urllib.request.urlopen(f"{base}/v1/robots/{robot}/view.png") as r:
                size += len(r.read())
                got += 1
PY
}

run() { # run LABEL WATCH
  local label=$1 watch=$2
  "$BIN/stereonav" serve --no-zenoh --workers 2 --grpc-addr 127.0.0.1:51210 \
    --http-addr 127.0.0.1:8291 2>"$OUT/$label.log" &
  pid=$!
  sleep 2
  if [ "$watch" = yes ]; then
    watch_console http://127.0.0.1:8291 &
    watcher=$!
    sleep 0.5
  fi
  echo "$label: $("$BIN/stereonav-tools" load --server http://127.0.0.1:51210 --json \
    --robots "$ROBOTS" --rate "$RATE" --seconds "$SECONDS_EACH" --server-pid "$pid")"
  if [ -n "$watcher" ]; then
    kill -TERM "$watcher"; wait "$watcher" || true; watcher=""
  fi
  kill -TERM "$pid"; wait "$pid" || true; pid=""
}

for round in $(seq "$ROUNDS"); do
  run "plain-$round" no
  run "console-$round" yes
done
