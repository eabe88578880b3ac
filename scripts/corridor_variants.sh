#!/usr/bin/env bash
# Closed-loop robustness check: pairs of simulated robots drive `corridor-box` variants
# (noise seed, start offset ±8 cm, start heading ±4°) to the goal behind the box, two at a
# time against one fresh `stereonav serve` per pair (release binaries from target/release;
# build them first: cargo build --release --workspace). Prints each run's outcome and a
# summary. Not a test: it takes about 15 s a pair.
#
#   scripts/corridor_variants.sh [PAIRS] [FIRST]     (default 40 pairs from 1)
#
# More arguments for the service with SERVE_ARGS (e.g. SERVE_ARGS="--config my.toml").
set -euo pipefail

pairs=${1:-40}
first=${2:-1}
root=$(cd "$(dirname "$0")/.." && pwd)
bin="$root/target/release"
for b in stereonav stereonav-agent; do
    [[ -x "$bin/$b" ]] || { echo "$bin/$b is not built: cargo build --release --workspace" >&2; exit 2; }
done
work=$(mktemp -d)
svc=""
trap '[[ -n "$svc" ]] && kill "$svc" 2>/dev/null; rm -rf "$work"' EXIT
grpc=56051
http=56080

for i in $(seq "$first" $((first + pairs - 1))); do
    "$bin/stereonav" serve --no-zenoh --workers 2 --grpc-addr 127.0.0.1:$grpc \
        --http-addr 127.0.0.1:$http ${SERVE_ARGS:-} >"$work/serve.log" 2>&1 &
    svc=$!
    for _ in $(seq 50); do
        (echo >/dev/tcp/127.0.0.1/$grpc) 2>/dev/null && break
        sleep 0.1
    done
    agents=()
    for k in a b; do
        python3 - "$root/scenes/corridor-box.toml" "$work/scene-$i-$k.toml" "$i" "$k" <<'EOF'
import random, re, sys
src, dst, i, k = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
rng = random.Random(i * 31 + ord(k))
text = open(src).read()
text = re.sub(r"^seed = \d+", f"seed = {100 + 2 * i + (k == 'b')}", text, flags=re.M)
text = re.sub(r"^y = 0\.0", f"y = {rng.uniform(-0.08, 0.08):.3f}", text, flags=re.M)
text = re.sub(r"^yaw_deg = 0\.0", f"yaw_deg = {rng.uniform(-4, 4):.2f}", text, flags=re.M)
open(dst, "w").write(text)
EOF
        "$bin/stereonav-agent" --server http://127.0.0.1:$grpc --robot-id "r$i-$k" \
            --sim-scene "$work/scene-$i-$k.toml" --goal 3,0 --capture-hz 4 --max-seconds 45 \
            --trajectory-out "$work/traj-$i-$k.json" >/dev/null 2>&1 &
        agents+=($!)
    done
    wait "${agents[@]}" || true
    kill "$svc" 2>/dev/null || true
    wait "$svc" 2>/dev/null || true
    svc=""
done

python3 - "$work" <<'EOF'
import glob, json, math, os, sys
runs = []
for f in sorted(glob.glob(os.path.join(sys.argv[1], "traj-*.json"))):
    t = json.load(open(f))
    # Footprint (radius 0.205 m) clearance to the box (x 1.45..1.75, y -0.2..0.2).
    clear = min(
        math.hypot(max(1.45 - p[1], 0, p[1] - 1.75), max(-0.2 - p[2], 0, p[2] - 0.2)) - 0.205
        for p in t["poses"]
    )
    status = t["outcome"]["status"]
    why = t["outcome"].get("why", "")
    name = os.path.basename(f)[5:-5]
    print(f"{name:8} {status:13} {t['poses'][-1][0]:5.1f} s  clearance {clear:.3f} m  {why}")
    runs.append((status, t["poses"][-1][0], clear))
reached = [r for r in runs if r[0] == "reached"]
print(f"reached {len(reached)} of {len(runs)}", end="")
if reached:
    times = sorted(r[1] for r in reached)
    print(f"; time median {times[len(times) // 2]:.1f} s, max {times[-1]:.1f} s", end="")
print(f"; smallest clearance {min(r[2] for r in runs):.3f} m" if runs else "")
EOF
