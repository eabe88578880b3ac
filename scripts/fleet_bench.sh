#!/usr/bin/env bash
# The fleet's figures (docs/BENCHMARKS.md, issue 17): the latency the forwarding hop adds,
# and throughput with 1 and 3 replicas, on this machine, with release binaries.
#   scripts/fleet_bench.sh hop|throughput [SECONDS]
# Prints one `stereonav load --json` line per case.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN_DIR:-target/release}
SECONDS_EACH=${2:-20}
OUT=$(mktemp -d)
ROUTER=tcp/127.0.0.1:7600
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

router() { "$BIN/zenoh-router" --listen "$ROUTER" 2>"$OUT/router.log" & pids+=($!); sleep 1; }
# replica ID GRPC_PORT HTTP_PORT [WORKERS]
replica() {
  "$BIN/stereonav" serve --replica-id "$1" --zenoh-mode client --zenoh-connect "$ROUTER" \
    --grpc-addr "127.0.0.1:$2" --http-addr "127.0.0.1:$3" --workers "${4:-2}" 2>"$OUT/$1.log" &
  pids+=($!)
}
stop_all() { cleanup; pids=(); sleep 1; }
load() { "$BIN/stereonav-tools" load --json --seconds "$SECONDS_EACH" "$@"; }

case "${1:-}" in
  hop)
    # One robot (load-0) at 2 Hz over the gRPC stream: no queueing, the hop alone.
    "$BIN/stereonav" serve --no-zenoh --grpc-addr 127.0.0.1:51100 --http-addr 127.0.0.1:8190 2>"$OUT/single.log" &
    pids+=($!); sleep 2
    echo "single service: $(load --server http://127.0.0.1:51100 --robots 1 --rate 2)"
    stop_all
    router; replica r1 51101 8191; sleep 2
    echo "one replica, forwarded to itself: $(load --server http://127.0.0.1:51101 --robots 1 --rate 2)"
    replica r2 51102 8192; sleep 2
    # load-0's owner among r1, r2 is r2 (rendezvous): streamed to r1, forwarded to r2.
    echo "two replicas, forwarded to the other: $(load --server http://127.0.0.1:51101 --robots 1 --rate 2)"
    ;;
  throughput)
    # Four robots at 10 Hz over Zenoh through the router: one replica, then three.
    router; replica r1 51101 8191; sleep 2
    echo "1 replica: $(load --zenoh "$ROUTER" --robots 4 --rate 10)"
    stop_all
    router; replica r1 51101 8191; replica r2 51102 8192; replica r3 51103 8193; sleep 3
    echo "3 replicas: $(load --zenoh "$ROUTER" --robots 4 --rate 10)"
    curl -s http://127.0.0.1:8191/v1/replicas; echo
    ;;
  *) echo "usage: $0 hop|throughput [SECONDS]" >&2; exit 2 ;;
esac
