#!/usr/bin/env bash
# HTTP load benchmark (issue 7): wrk against the release server while simulated robots feed
# it over zenoh (`fleetmap-server demo`: real agents, real time, one process).
#
#   1. GET /api/v1/map with 100 robots (fleet_4_200 regenerated for 100: landmarks, no lidar);
#   2. one grid tile as a PNG (grid.png over tile (0, 0)'s 32 × 32 cells) with the warehouse
#      scenario's 3 lidar robots mapping with grid-rbpf (no shipped scenario has 100 lidars).
#
# Each URL is loaded paced (bench/wrk_paced.lua: CONNECTIONS × PACE_MS ≈ the offered rate;
# 24 × 10 ms ≈ 2,000 req/s with the server's latency) and then closed-loop (as fast as wrk can).
#
#   bench/http_load.sh
#   ROBOTS=50 CONNECTIONS=40 PACE_MS=10 DURATION=30 bench/http_load.sh
#
# Needs wrk (`apt-get install -y wrk`). The servers' stderr goes to $LOG. FLEETMAP_BIN=path
# skips the build and uses that binary.
set -euo pipefail
cd "$(dirname "$0")/.."
ROBOTS=${ROBOTS:-100}
CONNECTIONS=${CONNECTIONS:-24}
THREADS=${THREADS:-2}
PACE_MS=${PACE_MS:-10}
DURATION=${DURATION:-20}
WARMUP=${WARMUP:-20}
HTTP=${HTTP:-127.0.0.1:18080}
ZENOH=${ZENOH:-tcp/127.0.0.1:17447}
LOG=${LOG:-/tmp/fleetmap-http-load.log}
command -v wrk >/dev/null || { echo "wrk not found: apt-get install -y wrk" >&2; exit 1; }

# A private copy: another build into a shared target directory cannot swap the binary mid-run.
BIN=$(mktemp /tmp/fleetmap-server.XXXXXX)
if [ -n "${FLEETMAP_BIN:-}" ]; then
  cp "$FLEETMAP_BIN" "$BIN" # an already built binary of this checkout
else
  cargo build --release -p fleetmap-server >&2
  cp "${CARGO_TARGET_DIR:-target}/release/fleetmap-server" "$BIN"
fi
chmod +x "$BIN"
SERVER=
trap '[ -n "$SERVER" ] && kill "$SERVER" 2>/dev/null; rm -f "$BIN"' EXIT

start_demo() { # scenario robots filter
  "$BIN" demo --scenario "$1" --robots "$2" --filter "$3" --http "$HTTP" --zenoh "$ZENOH" --http-rate-limit 0 \
    --duration $((WARMUP + 2 * DURATION + 30)) >>"$LOG" 2>&1 &
  SERVER=$!
  echo "== demo $1 with $2 robots (pid $SERVER); warming up ${WARMUP}s" >&2
  sleep "$WARMUP"
  curl -sf "http://$HTTP/api/v1/stats"; echo
}

stop_demo() {
  kill "$SERVER" 2>/dev/null || true
  wait "$SERVER" 2>/dev/null || true
  SERVER=
}

load() { # url
  echo "== $1: paced, $CONNECTIONS connections x ${PACE_MS} ms"
  PACE_MS=$PACE_MS wrk -t"$THREADS" -c"$CONNECTIONS" -d"${DURATION}s" --latency -s bench/wrk_paced.lua "$1"
  echo "== $1: closed loop, $CONNECTIONS connections"
  PACE_MS=0 wrk -t"$THREADS" -c"$CONNECTIONS" -d"${DURATION}s" --latency -s bench/wrk_paced.lua "$1"
}

start_demo fleet_4_200 "$ROBOTS" seif
load "http://$HTTP/api/v1/map"
curl -sf "http://$HTTP/metrics" | grep -E '^fleetmap_(map_version|fusion_latency_seconds_(count|sum)) ' || true
stop_demo

start_demo warehouse 3 grid-rbpf
TILE_M=$(curl -sf "http://$HTTP/api/v1/grid/meta" | sed -n 's/.*"tile_size_m":\([0-9.]*\).*/\1/p')
TILE_URL="http://$HTTP/api/v1/grid.png?x0=0&y0=0&x1=${TILE_M:-1.6}&y1=${TILE_M:-1.6}"
curl -s -o /dev/null -w "tile: HTTP %{http_code}, %{size_download} bytes\n" "$TILE_URL"
load "$TILE_URL"
stop_demo
