#!/usr/bin/env bash
# The grid RBPF's accuracy over many seeds of the synthetic odometry noise and the filter.
#
#   bench/grid_seeds.sh [FIRST_SEED LAST_SEED] [-- extra eval args]
#
# One seed is one draw of a chaotic process: on intel-corrected.log at 30 particles the
# no-alignment ATE of seeds 1-12 spans 0.09-0.50 m, so a change judged on seed 1 alone can look
# better or worse by chance. This runs `fleetmap-agent eval --dataset carmen --json` for every
# seed (JOBS at a time, one thread each; default 2) and prints, per seed and as median / mean /
# max: the ATE with no alignment (the issue's measure: same known start), the ATE after a rigid
# fit (the TUM benchmark's ATE, Sturm et al. 2012), the per-scan RPE, and the map's precision
# and recall against the map the same scans make at the corrected poses. Run from the
# repository root; needs python3. AGENT (default: build target/release/fleetmap-agent), LOG
# (default ../shared/data/carmen/intel-corrected.log), PARTICLES (30), JOBS (2), and OUT (a file
# to which one JSON line per seed is appended).
set -euo pipefail

first=1 last=12
if [ $# -ge 2 ] && [ "$1" != "--" ]; then
  first=$1 last=$2
  shift 2
fi
[ "${1:-}" = "--" ] && shift
extra=("$@")
case "$first$last" in *[!0-9]*) sed -n '2,15p' "$0" >&2; exit 2 ;; esac
[ "$first" -le "$last" ] || { echo "grid_seeds: FIRST_SEED $first > LAST_SEED $last" >&2; exit 2; }
log=${LOG:-../shared/data/carmen/intel-corrected.log}
particles=${PARTICLES:-30}
jobs=${JOBS:-2}
[ -r "$log" ] || { echo "grid_seeds: cannot read the log $log (set LOG=...)" >&2; exit 2; }
if [ -z "${AGENT:-}" ]; then
  cargo build --release -p fleetmap-agent >&2
  AGENT=${CARGO_TARGET_DIR:-target}/release/fleetmap-agent
fi
[ -x "$AGENT" ] || { echo "grid_seeds: $AGENT is not an executable" >&2; exit 2; }

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
# A private copy, so that a rebuild cannot swap the binary mid-run.
cp "$AGENT" "$scratch/agent"

export scratch log particles
export EXTRA="${extra[*]:-}"
seq "$first" "$last" | xargs -P "$jobs" -I{} sh -c '
  RAYON_NUM_THREADS=1 "$scratch/agent" eval --dataset carmen --path "$log" --filter grid-rbpf \
    --particles "$particles" --seed {} --json $EXTRA > "$scratch/{}.json" 2> "$scratch/{}.err" \
    || { echo "grid_seeds: seed {} failed:" >&2; cat "$scratch/{}.err" >&2; exit 255; }'

python3 - "$scratch" "$first" "$last" "${OUT:-}" <<'EOF'
import json, statistics, sys
scratch, first, last, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
columns = [
    ("ATE [m]", lambda d: d["ate_rmse_m"]),
    ("rigid-fit ATE [m]", lambda d: d["grid"]["ate_rigid_fit_rmse_m"]),
    ("RPE [m]", lambda d: d["grid"]["rpe_translation_rmse_m"]),
    ("RPE [rad]", lambda d: d["grid"]["rpe_rotation_rmse_rad"]),
    ("map precision", lambda d: d["grid"]["map_precision"]),
    ("map recall", lambda d: d["grid"]["map_recall"]),
    ("ms/update", lambda d: d["grid"]["ms_per_update_mean"]),
]
runs = [json.load(open(f"{scratch}/{seed}.json")) for seed in range(first, last + 1)]
print("| seed | " + " | ".join(name for name, _ in columns) + " |")
print("|---:|" + "---:|" * len(columns))
for d in runs:
    print(f"| {d['seed']} | " + " | ".join(f"{get(d):.3f}" for _, get in columns) + " |")
for label, summary in [("median", statistics.median), ("mean", statistics.fmean), ("max", max)]:
    print(f"| {label} | " + " | ".join(f"{summary([get(d) for d in runs]):.3f}" for _, get in columns) + " |")
if out:
    with open(out, "a") as f:
        for d in runs:
            f.write(json.dumps({k: v for k, v in d.items() if k != "plot"}) + "\n")
EOF
