#!/usr/bin/env bash
# Time MRPT's grid-map RBPF-SLAM (rbpf-slam, CMetricMapBuilderRBPF) on the GMapping-corrected
# Intel Research Lab log with seeded noisy odometry, at 5 cm and 15 / 30 particles. See README.md.
#
# usage: bench/mrpt_rbpf/run.sh [--scans N] [--particles "15 30"] [--pf "2 3"] [--check-only]
#   --scans N        convert and run only the first N scans of the log (default: all)
#   --particles L    particle counts (default "15 30")
#   --pf L           MRPT PF_algorithm values: 2 = pfOptimalProposal (default), 3 = pfAuxiliaryPFOptimal
#   --check-only     build the converter and check it against the Rust loader's golden values
# env: CARMEN_LOG   input log (default /work/shared/data/carmen/intel-corrected.log)
#      SEED=1       noise seed; ALPHA=0.0025,0.0001,0.0025,0.0001 (carmen.rs DEFAULT_ODOMETRY_ALPHA)
#      CPU=         core to pin rbpf-slam to (taskset -c N; default: no pinning, it is single-threaded)
#      TIMEOUT_S=900  wall-time bound per rbpf-slam run
#      OUT=bench/mrpt_rbpf/out  scratch dir (rawlogs, logs, maps; git-ignored)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
OUT=${OUT:-$HERE/out}
CARMEN_LOG=${CARMEN_LOG:-/work/shared/data/carmen/intel-corrected.log}
SEED=${SEED:-1}
ALPHA=${ALPHA:-0.0025,0.0001,0.0025,0.0001}
CPU=${CPU:-}
TIMEOUT_S=${TIMEOUT_S:-900}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
SCANS=""; PARTICLES="15 30"; PFS="2"; CHECK_ONLY=0
while [ $# -gt 0 ]; do
  case "$1" in
    --scans) SCANS=$2; shift 2 ;;
    --particles) PARTICLES=$2; shift 2 ;;
    --pf) PFS=$2; shift 2 ;;
    --check-only) CHECK_ONLY=1; shift ;;
    *) sed -n '2,16p' "$0" >&2; exit 2 ;;
  esac
done

for tool in g++ rbpf-slam python3 /usr/bin/time; do
  command -v "$tool" >/dev/null || {
    echo "needs $tool (Debian: apt-get install g++ mrpt-apps libmrpt-obs-dev time python3)" >&2; exit 1; }
done
PIN=(); [ -n "$CPU" ] && PIN=(taskset -c "$CPU")
mkdir -p "$OUT" "$HERE/results"

# --- build the converter ------------------------------------------------------------------
# Debian's MRPT 2.5 ships CMake package files but no pkg-config files: the module include
# directories are /usr/include/mrpt/<module>/include.
CONVERTER=$OUT/carmen_to_rawlog
if [ ! -x "$CONVERTER" ] || [ "$HERE/carmen_to_rawlog.cpp" -nt "$CONVERTER" ]; then
  INCLUDES=()
  for d in /usr/include/mrpt/*/include; do INCLUDES+=(-isystem "$d"); done
  echo "== building $CONVERTER"
  g++ -std=c++17 -O2 -Wall -Wextra "${INCLUDES[@]}" -isystem /usr/include/eigen3 \
    "$HERE/carmen_to_rawlog.cpp" -o "$CONVERTER" \
    -lmrpt-obs -lmrpt-poses -lmrpt-io -lmrpt-serialization -lmrpt-system -lmrpt-math -lmrpt-core
fi

# --- the converter's noise equals the Rust loader's, bit for bit ---------------------------
# First three increments (rot1, trans, rot2 as f64 bits) for the committed fixture, seed 1,
# default alphas: the same values as GOLDEN_SEED_1 in agent/tests/carmen_loader.rs.
GOLDEN="13823399518181492140 4592219415946197417 13821326510644787167 \
4608278506924165155 4583771805928232612 13833708732517794452 \
4602755204424486020 13807214596889152336 13831080758773042010"
"$CONVERTER" --seed 1 --dump-odometry "$OUT/golden_check.txt" \
  "$ROOT/agent/tests/data/carmen/intel-excerpt.log" "$OUT/golden_check.rawlog" 2>/dev/null
GOT=$(head -3 "$OUT/golden_check.txt" | awk '{printf "%s %s %s ", $5, $6, $7}' | sed 's/ $//')
if [ "$GOT" != "$GOLDEN" ]; then
  echo "converter noise differs from the Rust loader's golden values:" >&2
  echo "  got  $GOT" >&2; echo "  want $GOLDEN" >&2; exit 1
fi
echo "== converter reproduces the Rust loader's noisy odometry (golden values of the fixture)"
[ "$CHECK_ONLY" = 1 ] && exit 0

# --- convert ------------------------------------------------------------------------------
NAME=$(basename "$CARMEN_LOG" .log)_seed${SEED}${SCANS:+_first$SCANS}
RAWLOG=$OUT/$NAME.rawlog
"$CONVERTER" --seed "$SEED" --alpha "$ALPHA" ${SCANS:+--max-scans "$SCANS"} \
  --dump-odometry "$OUT/$NAME.odometry.txt" --ground-truth "$OUT/$NAME.ground_truth.txt" \
  "$CARMEN_LOG" "$RAWLOG"

# --- run ----------------------------------------------------------------------------------
MRPT_VER=$(dpkg-query -W -f='${Version}' mrpt-apps 2>/dev/null || echo unknown)
MACHINE="$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'), $(nproc --all) cores"
for PF in $PFS; do
  for N in $PARTICLES; do
    D=$OUT/${NAME}_pf${PF}_p${N}; rm -rf "$D"; mkdir -p "$D"
    sed -e "s#@RAWLOG@#$RAWLOG#" -e "s#@OUTDIR@#$D/mrpt#" -e "s#@PF_ALGORITHM@#$PF#" -e "s#@PARTICLES@#$N#" \
      "$HERE/gridmapping_intel_5cm.ini" > "$D/rbpf.ini"
    load0=$(cut -d' ' -f1-3 /proc/loadavg)
    echo "== rbpf-slam PF_algorithm=$PF, $N particles, $NAME (load $load0)"
    status=0
    (cd "$D" && exec timeout "$TIMEOUT_S" /usr/bin/time -v -o time.txt "${PIN[@]}" rbpf-slam rbpf.ini \
      > rbpf.log 2>&1 </dev/null) || status=$?
    load1=$(cut -d' ' -f1-3 /proc/loadavg)
    [ "$status" = 124 ] && echo "   timed out after $TIMEOUT_S s (numbers cover the scans done)"
    timing=$(python3 "$HERE/parse_log.py" "$D/rbpf.log" "$D/time.txt" "pf${PF}_p${N}")
    ate=$(python3 "$HERE/ate.py" "$OUT/$NAME.ground_truth.txt" "$D/mrpt/log_estimated_path.txt" 2>/dev/null || echo '{}')
    python3 - "$timing" "$ate" <<EOF | tee -a "$HERE/results/runs.jsonl"
import json, sys
run = json.loads(sys.argv[1]); run.update(json.loads(sys.argv[2]))
run.update({"date": "$(date -u +%FT%TZ)", "log": "$NAME", "pf_algorithm": $PF, "particles": $N,
            "resolution_m": 0.05, "seed": $SEED, "alpha": "$ALPHA", "exit": $status,
            "load_before": "$load0", "load_after": "$load1", "pin": "${PIN[*]:-none}",
            "mrpt": "$MRPT_VER", "machine": "$MACHINE"})
print(json.dumps(run))
EOF
  done
done

python3 - "$HERE/results/runs.jsonl" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print(f"\n{'date':20} {'log':28} {'PF':>2} {'N':>3} {'upd':>4} {'ms/upd':>7} {'p50':>6} {'p99':>6} {'max':>6} "
      f"{'scans/s':>7} {'cpu ms/upd':>10} {'RSS MiB':>7} {'ATE m':>6}  load")
for r in rows[-12:]:
    print(f"{r['date']:20} {r['log']:28} {r['pf_algorithm']:>2} {r['particles']:>3} {r['updates']:>4} "
          f"{r['ms_per_update_mean']:7.1f} {r['ms_per_update_median']:6.1f} {r['ms_per_update_p99']:6.1f} "
          f"{r['ms_per_update_max']:6.1f} {r['scans_per_s']:7.2f} {r['cpu_ms_per_update']:10.1f} "
          f"{r['peak_rss_mib']:7.0f} {r.get('ate_rmse_m', float('nan')):6.2f}  {r['load_before']}")
EOF
