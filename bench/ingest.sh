#!/usr/bin/env bash
# End-to-end server benchmark: ingest throughput over real zenoh (bare zenoh vs the full
# fusion server) and publish → visible-over-HTTP latency under a paced load.
#
#   bench/ingest.sh                      # 100 robots, 10 sessions, 500 messages each
#   bench/ingest.sh --robots 50 --rate 30000
#
# Prints one JSON line (see `fleetmap-server bench-ingest --help` for the fields); progress
# goes to stderr. Every phase runs in this one process on loopback TCP.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p fleetmap-server >&2
exec target/release/fleetmap-server bench-ingest "$@"
