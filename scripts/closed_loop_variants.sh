#!/usr/bin/env bash
# Closed-loop success rate of one scene over many variants: each run renders SCENE with
# another noise seed, the start moved by up to ±5 cm and turned by up to ±3°, and drives
# one simulated robot to GOAL against a fresh `stereonav serve` at the agent's defaults
# (5 Hz capture, 300 ms result timeout), as a new user would. Release binaries from
# $BIN_DIR (default target/release; build them first: cargo build --release --workspace).
# Prints each run (outcome, time to goal, true footprint clearance to the nearest box or
# wall, recoveries) and a summary line. Not a test: a run takes 15–60 s.
#
#   scripts/closed_loop_variants.sh SCENE.toml X,Y [RUNS] [FIRST]   (default 10 runs from 1)
#
# Keep the run directory (TRAJ.json and scene of every run) with KEEP=DIR; pass the service
# more arguments with SERVE_ARGS (e.g. SERVE_ARGS="--config my.toml").
set -euo pipefail

scene=${1:?scene file}
goal=${2:?goal X,Y}
runs=${3:-10}
first=${4:-1}
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${BIN_DIR:-$root/target/release}
for b in stereonav stereonav-agent; do
    [[ -x "$bin/$b" ]] || { echo "$bin/$b is not built: cargo build --release --workspace" >&2; exit 2; }
done
work=${KEEP:-$(mktemp -d)}
mkdir -p "$work"
svc=""
trap '[[ -n "$svc" ]] && kill "$svc" 2>/dev/null; [[ -z "${KEEP:-}" ]] && rm -rf "$work"' EXIT
grpc=${GRPC_PORT:-56151}
http=${HTTP_PORT:-56180}
name=$(basename "$scene" .toml)

for i in $(seq "$first" $((first + runs - 1))); do
    "$bin/stereonav" serve --no-zenoh --grpc-addr 127.0.0.1:$grpc \
        --http-addr 127.0.0.1:$http ${SERVE_ARGS:-} >"$work/serve-$i.log" 2>&1 &
    svc=$!
    for _ in $(seq 100); do
        (echo >/dev/tcp/127.0.0.1/$grpc) 2>/dev/null && break
        sleep 0.1
    done
    python3 - "$scene" "$work/scene-$i.toml" "$i" <<'PY'
import random, re, sys
src, dst, i = sys.argv[1], sys.argv[2], int(sys.argv[3])
rng = random.Random(1000 + i)
text = open(src).read()
text = re.sub(r"^seed = \d+", f"seed = {200 + i}", text, flags=re.M)
robot, rest = text.split("[robot]", 1)
head, _, tail = rest.partition("\n[")
def shift(key, d):
    global head
    head = re.sub(rf"^{key} = (-?[\d.]+)", lambda m: f"{key} = {float(m.group(1)) + d:.3f}", head, flags=re.M)
shift("x", rng.uniform(-0.05, 0.05))
shift("y", rng.uniform(-0.05, 0.05))
shift("yaw_deg", rng.uniform(-3.0, 3.0))
open(dst, "w").write(robot + "[robot]" + head + ("\n[" + tail if tail else ""))
PY
    "$bin/stereonav-agent" --server http://127.0.0.1:$grpc --robot-id "r$i" \
        --sim-scene "$work/scene-$i.toml" --goal="$goal" --max-seconds 90 \
        --trajectory-out "$work/traj-$i.json" >/dev/null 2>&1 || true
    kill "$svc" 2>/dev/null || true
    wait "$svc" 2>/dev/null || true
    svc=""
done

python3 - "$work" "$name" "$first" "$runs" <<'PY'
import json, math, os, sys, tomllib
work, name, first, runs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
RADIUS = 0.205
def rects(scene):
    for b in scene.get("boxes", []):
        if "visible_frames" not in b:
            yield b["center"], b["size"][:2], b.get("yaw_deg", 0.0)
    for w in scene.get("walls", []):
        (x0, y0), (x1, y1) = w["from"], w["to"]
        yield [(x0 + x1) / 2, (y0 + y1) / 2], [math.hypot(x1 - x0, y1 - y0), w.get("thickness", 0.1)], math.degrees(math.atan2(y1 - y0, x1 - x0))
rows = []
for i in range(first, first + runs):
    path = os.path.join(work, f"traj-{i}.json")
    if not os.path.exists(path):
        print(f"{name} run {i}: no TRAJ.json"); rows.append(("missing", None, None)); continue
    t = json.load(open(path))
    scene = tomllib.load(open(os.path.join(work, f"scene-{i}.toml"), "rb"))
    shapes = list(rects(scene))
    clear = math.inf
    for p in t["poses"]:
        for c, size, yaw in shapes:
            s, co = math.sin(math.radians(yaw)), math.cos(math.radians(yaw))
            dx, dy = p[1] - c[0], p[2] - c[1]
            lx, ly = co * dx + s * dy, -s * dx + co * dy
            clear = min(clear, math.hypot(max(abs(lx) - size[0] / 2, 0), max(abs(ly) - size[1] / 2, 0)) - RADIUS)
    status = t["outcome"]["status"]
    why = t["outcome"].get("why", "")
    rec = ",".join(sorted({r[1] for r in t.get("recoveries", [])}))
    print(f"{name} run {i:3}: {status:13} {t['poses'][-1][0]:5.1f} s  clearance {clear:.3f} m  {rec:20} {why}")
    rows.append((status, t["poses"][-1][0], clear))
reached = [r for r in rows if r[0] == "reached"]
summary = {"scene": name, "runs": len(rows), "reached": len(reached)}
if reached:
    times = sorted(r[1] for r in reached)
    summary["time_median_s"] = round(times[len(times) // 2], 1)
    summary["time_max_s"] = round(times[-1], 1)
clears = [r[2] for r in rows if r[2] is not None]
if clears:
    summary["clearance_min_m"] = round(min(clears), 3)
    summary["clearance_median_m"] = round(sorted(clears)[len(clears) // 2], 3)
print(json.dumps(summary))
PY
