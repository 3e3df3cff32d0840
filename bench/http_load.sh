#!/usr/bin/env bash
# HTTP load benchmark (issue 7): wrk against the release server while simulated robots feed
# it over zenoh (`fleetmap-server demo`: real agents, real time, one process).
#
#   1. GET /api/v1/map with 100 robots (fleet_4_200 regenerated for 100: landmarks, no lidar);
#   2. one grid tile as a PNG (grid.png over tile (0, 0)'s 32 × 32 cells) with the warehouse
#      scenario's 3 lidar robots mapping with grid-rbpf (no shipped scenario has 100 lidars)
#      and, so that 100 robots feed the server here too, 97 more landmark robots (r4..r100 of
#      fleet_4_200 regenerated for 100, SEIF) as separate `fleetmap-agent run` processes at
#      nice 10, like the demo's own robots (server/src/demo.rs: on a fleet their filters run
#      on their own computers).
#
# Each URL is loaded paced (bench/wrk_paced.lua: CONNECTIONS × PACE_MS ≈ the offered rate;
# 24 × 10 ms ≈ 2,000 req/s with the server's latency) and then closed-loop (as fast as wrk can).
#
#   bench/http_load.sh
#   ROBOTS=50 CONNECTIONS=40 PACE_MS=10 DURATION=30 bench/http_load.sh
#
# Needs wrk (`apt-get install -y wrk`). The servers' and agents' stderr goes to $LOG.
# FLEETMAP_BIN=path and FLEETMAP_AGENT_BIN=path skip the build and use those binaries.
# BACKGROUND_ROBOTS=0 leaves the tile phase to the 3 lidar robots.
set -euo pipefail
cd "$(dirname "$0")/.."
ROBOTS=${ROBOTS:-100}
BACKGROUND_ROBOTS=${BACKGROUND_ROBOTS:-97}
CONNECTIONS=${CONNECTIONS:-24}
THREADS=${THREADS:-2}
PACE_MS=${PACE_MS:-10}
DURATION=${DURATION:-20}
WARMUP=${WARMUP:-20}
HTTP=${HTTP:-127.0.0.1:18080}
ZENOH=${ZENOH:-tcp/127.0.0.1:17447}
LOG=${LOG:-/tmp/fleetmap-http-load.log}
command -v wrk >/dev/null || { echo "wrk not found: apt-get install -y wrk" >&2; exit 1; }

. bench/lib.sh
BIN=$(mktemp /tmp/fleetmap-server.XXXXXX)
AGENT_BIN=$(mktemp /tmp/fleetmap-agent.XXXXXX)
FLEET_TOML=$(mktemp /tmp/fleetmap-fleet100.XXXXXX.toml)
private_binaries "$BIN" "$AGENT_BIN"
# fleet_4_200 with 100 robots: the background robots' scenario (`count = 4` is the fleet size).
sed 's/^count = 4$/count = 100/' sim/scenarios/fleet_4_200.toml >"$FLEET_TOML"
grep -q '^count = 100$' "$FLEET_TOML" || { echo "could not set the fleet size in $FLEET_TOML" >&2; exit 1; }
SERVER=
AGENTS=()
cleanup() {
  [ -n "$SERVER" ] && kill "$SERVER" 2>/dev/null
  [ ${#AGENTS[@]} -gt 0 ] && kill "${AGENTS[@]}" 2>/dev/null
  rm -f "$BIN" "$AGENT_BIN" "$FLEET_TOML"
}
trap cleanup EXIT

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

start_background_robots() { # first last: robots rFIRST..rLAST of $FLEET_TOML, SEIF, nice 10
  for k in $(seq "$1" "$2"); do
    nice -n 10 "$AGENT_BIN" run --connect "$ZENOH" --robot-id "r$k" --scenario "$FLEET_TOML" \
      --filter seif >>"$LOG" 2>&1 &
    AGENTS+=($!)
  done
  echo "== $(($2 - $1 + 1)) background robots r$1..r$2 started" >&2
}

stop_background_robots() {
  [ ${#AGENTS[@]} -gt 0 ] && kill "${AGENTS[@]}" 2>/dev/null
  wait "${AGENTS[@]}" 2>/dev/null || true
  AGENTS=()
}

load() { # url
  echo "== $1: paced, $CONNECTIONS connections x ${PACE_MS} ms"
  PACE_MS=$PACE_MS wrk -t"$THREADS" -c"$CONNECTIONS" -d"${DURATION}s" --latency -s bench/wrk_paced.lua "$1"
  echo "== $1: closed loop, $CONNECTIONS connections"
  PACE_MS=0 wrk -t"$THREADS" -c"$CONNECTIONS" -d"${DURATION}s" --latency -s bench/wrk_paced.lua "$1"
}

start_demo fleet_4_200 "$ROBOTS" seif
load "http://$HTTP/api/v1/map"
echo "== after the load"; curl -sf "http://$HTTP/api/v1/stats"; echo
curl -sf "http://$HTTP/metrics" | grep -E '^fleetmap_(map_version|fusion_latency_seconds_(count|sum)) ' || true
stop_demo

start_demo warehouse 3 grid-rbpf
if [ "$BACKGROUND_ROBOTS" -gt 0 ]; then
  start_background_robots 4 $((3 + BACKGROUND_ROBOTS))
  sleep 10
  echo "== with the background robots"; curl -sf "http://$HTTP/api/v1/stats"; echo
fi
TILE_M=$(curl -sf "http://$HTTP/api/v1/grid/meta" | sed -n 's/.*"tile_size_m":\([0-9.]*\).*/\1/p')
TILE_URL="http://$HTTP/api/v1/grid.png?x0=0&y0=0&x1=${TILE_M:-1.6}&y1=${TILE_M:-1.6}"
curl -s -o /dev/null -w "tile: HTTP %{http_code}, %{size_download} bytes\n" "$TILE_URL"
load "$TILE_URL"
# The robots kept mapping under the load: compare with the counts printed after the warm-up.
echo "== after the load"; curl -sf "http://$HTTP/api/v1/stats"; echo
stop_background_robots
stop_demo
