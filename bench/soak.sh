#!/usr/bin/env bash
# Soak benchmark (issue 8): 100 simulated robots for 30 simulated minutes against one release
# server with its durable store, sped up; the server's resident memory and its store's size
# are sampled all along.
#
#   bench/soak.sh                              # 100 robots, 1800 s simulated at x10
#   ROBOTS=20 SIM_S=600 SPEED=20 bench/soak.sh
#
# The server is `fleetmap-server run` with a store (what a site runs); every robot is its own
# `fleetmap-agent run` process (SEIF on fleet_4_200 regenerated for ROBOTS robots, with a state
# directory, so its outbox and seq reservations are on disk too) at nice 10, as in
# bench/http_load.sh: on a fleet their filters run on their own computers. Robots that cannot
# keep up with SPEED on this machine run slower; the run ends when every robot has run SIM_S
# simulated seconds.
#
# Every SAMPLE_S seconds: wall time, the server's RSS (VmRSS of /proc/PID/status), the store
# file's size, the map version and landmark count and the messages the server accepted, as a
# CSV in OUT (default /tmp/fleetmap-soak). At the end one summary line: RSS after the warm-up
# (the first WARMUP_S seconds of wall time; default the first sixth of the run's wall time, i.e.
# of its simulated time, whether or not the robots kept up with SPEED) as mean, min, max and the
# largest deviation from the mean in %, and the store's size at the end of the warm-up and at
# the end; exit status 1 if RSS left mean ± 10 %.
#
# FLEETMAP_BIN=path and FLEETMAP_AGENT_BIN=path skip the build and use those binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
ROBOTS=${ROBOTS:-100}
SIM_S=${SIM_S:-1800}
SPEED=${SPEED:-10}
SAMPLE_S=${SAMPLE_S:-5}
WARMUP_S=${WARMUP_S:-}
HTTP=${HTTP:-127.0.0.1:18090}
ZENOH=${ZENOH:-tcp/127.0.0.1:17457}
OUT=${OUT:-/tmp/fleetmap-soak}
for tool in curl python3; do
  command -v "$tool" >/dev/null || { echo "$tool not found" >&2; exit 1; }
done

rm -rf "$OUT"
mkdir -p "$OUT/agents"
. bench/lib.sh
BIN="$OUT/fleetmap-server"
AGENT_BIN="$OUT/fleetmap-agent"
private_binaries "$BIN" "$AGENT_BIN"
LOG="$OUT/log"
STORE="$OUT/soak.redb"
CSV="$OUT/soak.csv"

SERVER=
AGENTS=()
cleanup() {
  [ ${#AGENTS[@]} -gt 0 ] && kill "${AGENTS[@]}" 2>/dev/null
  [ -n "$SERVER" ] && kill "$SERVER" 2>/dev/null
  true
}
trap cleanup EXIT

RUST_LOG=${RUST_LOG:-warn} "$BIN" run --zenoh "$ZENOH" --http "$HTTP" --store "$STORE" \
  >>"$LOG" 2>&1 &
SERVER=$!
for _ in $(seq 100); do
  curl -sf "http://$HTTP/api/v1/health" >/dev/null && break
  sleep 0.1
done
curl -sf "http://$HTTP/api/v1/health" >/dev/null || { echo "the server did not start; see $LOG" >&2; exit 1; }
echo "== server pid $SERVER, store $STORE; starting $ROBOTS robots (${SIM_S} s simulated at x$SPEED)" >&2

for k in $(seq "$ROBOTS"); do
  RUST_LOG=${RUST_LOG:-warn} nice -n 10 "$AGENT_BIN" run --connect "$ZENOH" --robot-id "r$k" \
    --scenario fleet_4_200 --robots "$ROBOTS" --filter seif --speed "$SPEED" --duration-s "$SIM_S" \
    --state-dir "$OUT/agents/r$k" --exit-when-done >>"$LOG" 2>&1 &
  AGENTS+=($!)
done

started=$(date +%s.%N)
echo "wall_s,rss_kib,store_bytes,map_version,landmarks,accepted" >"$CSV"
sample() {
  local now rss store stats fields
  now=$(awk -v a="$(date +%s.%N)" -v b="$started" 'BEGIN { printf "%.1f", a - b }')
  rss=$(awk '/^VmRSS:/ { print $2 }' "/proc/$SERVER/status")
  store=$(stat -c %s "$STORE" 2>/dev/null || echo 0)
  stats=$(curl -sf --max-time 5 "http://$HTTP/api/v1/stats" || echo '{}')
  fields=$(python3 -c 'import json, sys
s = json.load(sys.stdin)
print(",".join(str(v) for v in (s.get("version", ""), s.get("landmarks", ""), s.get("core", {}).get("accepted", ""))))' <<<"$stats")
  echo "$now,$rss,$store,$fields" >>"$CSV"
  echo "   t=${now}s rss=${rss}KiB store=${store}B version,landmarks,accepted=$fields" >&2
}

running() {
  local pid
  for pid in "${AGENTS[@]}"; do
    kill -0 "$pid" 2>/dev/null && return 0
  done
  return 1
}
while running; do
  kill -0 "$SERVER" 2>/dev/null || { echo "the server died; see $LOG" >&2; exit 1; }
  sample
  sleep "$SAMPLE_S"
done
sample
failed=0
for pid in "${AGENTS[@]}"; do
  wait "$pid" || failed=$((failed + 1))
done
AGENTS=()
echo "== robots done ($failed exited non-zero); final stats:" >&2
curl -sf "http://$HTTP/api/v1/stats" >&2
echo >&2
du -sh "$OUT/agents" | sed 's/^/== agents'"'"' state directories: /' >&2

awk -F, -v warmup="$WARMUP_S" -v robots="$ROBOTS" -v sim="$SIM_S" -v speed="$SPEED" -v failed="$failed" '
  NR == FNR { if (FNR > 1) run_t = $1; next }
  FNR == 1 { if (warmup == "") warmup = run_t / 6; next }
  { last_t = $1; last_store = $3; last_accepted = $6 }
  $1 <= warmup { warm_store = $3 }
  $1 > warmup {
    n += 1; sum += $2
    if (min == "" || $2 < min) min = $2
    if ($2 > max) max = $2
  }
  END {
    if (n == 0) { print "no samples after the warm-up" > "/dev/stderr"; exit 1 }
    mean = sum / n
    dev = 100 * ((max - mean) > (mean - min) ? (max - mean) : (mean - min)) / mean
    printf "{\"robots\":%d,\"sim_s\":%d,\"speed\":%s,\"wall_s\":%.0f,\"warmup_s\":%d,\"samples\":%d,", robots, sim, speed, last_t, warmup, n
    printf "\"rss_mean_mib\":%.1f,\"rss_min_mib\":%.1f,\"rss_max_mib\":%.1f,\"rss_max_deviation_pct\":%.1f,", mean / 1024, min / 1024, max / 1024, dev
    printf "\"store_after_warmup_mib\":%.2f,\"store_end_mib\":%.2f,\"accepted\":%d,\"robots_failed\":%d}\n", warm_store / 1048576, last_store / 1048576, last_accepted, failed
    exit (dev > 10 || failed > 0) ? 1 : 0
  }' "$CSV" "$CSV"
