#!/usr/bin/env bash
# Paired A/B timing of two fleetmap-agent builds on the grid RBPF eval (intel, 30 particles).
#
#   bench/ab_grid.sh BASE_AGENT CANDIDATE_AGENT [ROUNDS] [-- extra eval args]
#
# On a shared VM the same binary's time moves by ±15 % from run to run (other tenants). This
# runs both builds *at the same time*, one thread each, pinned to different cores, swapping the
# cores every round, so that both meet the same busy periods. A neighbour can still slow one
# core alone, so read a median within ±10 % as no change; bench/cachegrind_grid.sh counts
# instead. Prints, per round, each build's user CPU seconds, ms/update and ATE, then the median
# ratio candidate / base. Run from the repository root. Needs 2 cores, `taskset` (util-linux),
# GNU `time` and python3. LOG (default ../shared/data/carmen/intel-corrected.log),
# PARTICLES (30), SEED (1).
set -euo pipefail
. bench/lib.sh

if [ $# -lt 2 ]; then
  sed -n '2,13p' "$0" >&2
  exit 2
fi
base=$1 candidate=$2
shift 2
rounds=3
if [ $# -gt 0 ] && [ "$1" != "--" ]; then
  rounds=$1
  shift
fi
[ "${1:-}" = "--" ] && shift
extra=("$@")
log=${LOG:-../shared/data/carmen/intel-corrected.log}
particles=${PARTICLES:-30}
seed=${SEED:-1}
[ -r "$log" ] || { echo "ab_grid: cannot read the log $log (set LOG=...)" >&2; exit 2; }
[ "$(nproc)" -ge 2 ] || { echo "ab_grid: needs 2 cores, has $(nproc)" >&2; exit 2; }

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
private_agent_pair ab_grid "$scratch" "$base" "$candidate" || exit 2

run() { # NAME BINARY CORE ROUND
  RAYON_NUM_THREADS=1 /usr/bin/time -f "%U" -o "$scratch/$1.$4.time" taskset -c "$3" "$scratch/$2" eval \
    --dataset carmen --path "$log" --filter grid-rbpf --particles "$particles" --seed "$seed" --json "${extra[@]}" \
    >"$scratch/$1.$4.json" 2>"$scratch/$1.$4.err"
}

for ((round = 1; round <= rounds; round++)); do
  if ((round % 2)); then base_core=0 candidate_core=1; else base_core=1 candidate_core=0; fi
  run base a "$base_core" "$round" &
  base_pid=$!
  run candidate b "$candidate_core" "$round" &
  candidate_pid=$!
  wait "$base_pid" || { cat "$scratch/base.$round.err" >&2; exit 1; }
  wait "$candidate_pid" || { cat "$scratch/candidate.$round.err" >&2; exit 1; }
done

python3 - "$scratch" "$rounds" <<'EOF'
import json, statistics, sys
scratch, rounds = sys.argv[1], int(sys.argv[2])
def load(name, r):
    report = json.load(open(f"{scratch}/{name}.{r}.json"))
    user_s = float(open(f"{scratch}/{name}.{r}.time").read().split()[-1])
    return user_s, report["grid"]["ms_per_update_mean"], report["ate_rmse_m"]
ratios = []
print(f"{'round':>5}  {'base user s':>11} {'ms/update':>9} {'ATE m':>10}  {'cand. user s':>12} {'ms/update':>9} {'ATE m':>10}  ratio")
for r in range(1, rounds + 1):
    (bu, bm, ba), (cu, cm, ca) = load("base", r), load("candidate", r)
    ratios.append(cu / bu)
    print(f"{r:>5}  {bu:>11.2f} {bm:>9.2f} {ba:>10.6f}  {cu:>12.2f} {cm:>9.2f} {ca:>10.6f}  {cu / bu:.3f}")
print(f"median candidate/base CPU time: {statistics.median(ratios):.3f} over {rounds} rounds")
EOF
