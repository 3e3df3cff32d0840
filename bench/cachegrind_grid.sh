#!/usr/bin/env bash
# Instruction and cache-miss counts of two fleetmap-agent builds on the grid RBPF eval.
#
#   bench/cachegrind_grid.sh BASE_AGENT CANDIDATE_AGENT [SCANS]
#
# Counts do not depend on the other tenants of a shared VM, so they resolve the few-per-cent
# changes that timings there cannot (bench/ab_grid.sh; docs/BENCHMARKS.md, session 17). Each
# build runs under valgrind's cachegrind, one thread, on the first SCANS (default 60) scans of
# LOG (default ../shared/data/carmen/intel-corrected.log), both at once; cache simulation is on
# unless SIM=no (instructions only). About 16× slower than native with SIM=no: 200 scans take
# ≈ 2 min. Prints each build's ATE and the counts, and the ratios candidate / base. Run from the
# repository root. Needs valgrind and python3. PARTICLES (30), SEED (1).
set -euo pipefail
. bench/lib.sh

if [ $# -lt 2 ]; then
  sed -n '2,12p' "$0" >&2
  exit 2
fi
base=$1 candidate=$2 scans=${3:-60}
log=${LOG:-../shared/data/carmen/intel-corrected.log}
particles=${PARTICLES:-30}
seed=${SEED:-1}
sim=${SIM:-yes}
[ -r "$log" ] || { echo "cachegrind_grid: cannot read the log $log (set LOG=...)" >&2; exit 2; }
command -v valgrind >/dev/null || { echo "cachegrind_grid: needs valgrind (apt-get install valgrind)" >&2; exit 2; }
case $scans in '' | *[!0-9]* | 0) echo "cachegrind_grid: SCANS must be a positive whole number, got '$scans'" >&2; exit 2 ;; esac

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
private_agent_pair cachegrind_grid "$scratch" "$base" "$candidate" || exit 2
# The log's lines up to and including its SCANS-th laser scan.
awk -v n="$scans" '{ print } /^FLASER / && ++k == n { exit }' "$log" >"$scratch/prefix.log"

for name in a b; do
  RAYON_NUM_THREADS=1 valgrind --tool=cachegrind --cache-sim="$sim" --cachegrind-out-file=/dev/null \
    "$scratch/$name" eval --dataset carmen --path "$scratch/prefix.log" --filter grid-rbpf \
    --particles "$particles" --seed "$seed" --json >"$scratch/$name.json" 2>"$scratch/$name.err" &
done
wait -n || { cat "$scratch"/*.err >&2; exit 1; }
wait -n || { cat "$scratch"/*.err >&2; exit 1; }

python3 - "$scratch" "$scans" <<'EOF'
import json, re, sys
scratch, scans = sys.argv[1], sys.argv[2]
def counts(name):
    text = open(f"{scratch}/{name}.err").read()
    found = {}
    for key, label in [("I", r"I\s+refs"), ("D1", r"D1\s+misses"), ("LL", r"LL\s+misses")]:
        m = re.search(label + r":\s+([\d,]+)", text)
        if m:
            found[key] = int(m.group(1).replace(",", ""))
    return json.load(open(f"{scratch}/{name}.json"))["ate_rmse_m"], found
(ate_a, a), (ate_b, b) = counts("a"), counts("b")
print(f"first {scans} scans: ATE base {ate_a!r}, candidate {ate_b!r}")
for key in a:
    print(f"{key + (' refs' if key == 'I' else ' misses'):>10}: base {a[key]:>16,}  candidate {b[key]:>16,}  ratio {b[key] / a[key]:.3f}")
EOF
