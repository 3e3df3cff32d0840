#!/usr/bin/env bash
# A live laser fleet from one CARMEN log: a real `fleetmap-server run` in estimate mode and
# N `fleetmap-agent run --carmen LOG --piece K/N --own-frame` robots over zenoh on loopback.
# Prints when each robot was aligned (GET /api/v1/alignment, polled every second) and, at the
# end, the server's fusion-latency histogram (GET /metrics): a grid search that ran on the
# fusion task would show up there as latencies of its duration.
#
#   bench/live_carmen_fleet.sh LOG [ROBOTS=2] [SPEED=0] [PARTICLES=30]
#
# Needs release binaries (`cargo build --release -p fleetmap-server -p fleetmap-agent`) and
# curl, python3. SPEED 0 replays as fast as each robot maps.
set -euo pipefail
log=${1:?usage: $0 LOG [ROBOTS] [SPEED] [PARTICLES]}
robots=${2:-2}
speed=${3:-0}
particles=${4:-30}
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$root/target/release
work=$(mktemp -d)
port=$((17000 + RANDOM % 1000))
http=127.0.0.1:$((18000 + RANDOM % 1000))
cleanup() { kill $(jobs -p) 2>/dev/null || true; wait 2>/dev/null || true; }
trap cleanup EXIT

"$bin/fleetmap-server" run --zenoh "tcp/127.0.0.1:$port" --http "$http" --store none \
    --start-poses estimate --anchor r1 >"$work/server.log" 2>&1 &
until curl -sf "http://$http/api/v1/stats" >/dev/null; do sleep 0.2; done
started=$(date +%s.%N)
pids=()
for k in $(seq 1 "$robots"); do
    "$bin/fleetmap-agent" run --connect "tcp/127.0.0.1:$port" --robot-id "r$k" --carmen "$log" \
        --filter grid-rbpf --particles "$particles" --piece "$k/$robots" --own-frame --seed "$k" \
        --speed "$speed" --exit-when-done >"$work/r$k.log" 2>&1 &
    pids+=($!)
done
seen=""
while kill -0 "${pids[@]}" 2>/dev/null; do
    now=$(python3 -c "import time; print(f'{time.time() - $started:.0f}')")
    aligned=$(curl -sf "http://$http/api/v1/alignment" | python3 -c '
import json, sys
d = json.load(sys.stdin)
robots = d["robots"] if isinstance(d, dict) else d
print(" ".join(r["id"] for r in robots if r.get("aligned")))' || true)
    if [ "$aligned" != "$seen" ]; then
        echo "t=${now}s wall: aligned: ${aligned:-none}"
        seen=$aligned
    fi
    sleep 1
done
wait "${pids[@]}" || true
echo "agents done after $(python3 -c "import time; print(f'{time.time() - $started:.0f}')") s wall"
sleep 2
curl -sf "http://$http/api/v1/alignment" | python3 -c '
import json, sys
d = json.load(sys.stdin)
robots = d["robots"] if isinstance(d, dict) else d
for r in robots:
    print(r["id"], "aligned" if r.get("aligned") else "not aligned", json.dumps(r["world_from_robot"]), json.dumps(r["grid_alignment"]))'
curl -sf "http://$http/metrics" | grep -E '^fleetmap_fusion_latency_seconds_(bucket|count|sum)'
