#!/usr/bin/env bash
# Time MRPT's C++ 2-D EKF-SLAM (kf-slam, CRangeBearingKFSLAM2D, full EKF) per step
# versus landmarks in the state. See README.md.
#
# usage: bench/mrpt/run.sh [N ...]        (default: 100 300 1000)
#        bench/mrpt/run.sh --table        reprint the table from earlier runs
# env:   CPU=0        core to pin to (taskset -c); CPU= (empty) disables pinning
#        OMP_NUM_THREADS=1 (default; libmrpt links libgomp)
#        EXTRA_STEPS=  steps simulated after the first lap (default per N below)
#        OUT=bench/mrpt/out   scratch dir (rawlogs, logs; git-ignored)
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
OUT=${OUT:-$HERE/out}
CPU=${CPU-0}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
SIZES=("$@")
[ ${#SIZES[@]} -eq 0 ] && SIZES=(100 300 1000)
[ "${SIZES[0]}" = "--table" ] && SIZES=()

command -v simul-landmarks >/dev/null && command -v kf-slam >/dev/null || {
  echo "needs simul-landmarks and kf-slam (Debian: apt-get install mrpt-apps)" >&2; exit 1; }
PIN=(); [ -n "$CPU" ] && PIN=(taskset -c "$CPU")

mkdir -p "$OUT" "$HERE/results"
MRPT_VER=$(dpkg-query -W -f='${Version}' mrpt-apps 2>/dev/null || echo unknown)
{
  echo "# MRPT kf-slam timing, $(date -u +%FT%TZ)"
  echo "# mrpt-apps ${MRPT_VER}; $(kf-slam 2>&1 </dev/null | grep -m1 'MRPT C++ Library' | sed 's/^ *//')"
  echo "# CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'), $(nproc --all) cores; pin: ${PIN[*]:-none}; OMP_NUM_THREADS=$OMP_NUM_THREADS"
} > "$OUT/header.new"
[ ${#SIZES[@]} -gt 0 ] || [ ! -f "$OUT/header.txt" ] && mv "$OUT/header.new" "$OUT/header.txt" || rm -f "$OUT/header.new"

for N in "${SIZES[@]+"${SIZES[@]}"}"; do
  if [ -n "${EXTRA_STEPS:-}" ]; then EXTRA=$EXTRA_STEPS
  elif [ "$N" -le 100 ]; then EXTRA=300
  elif [ "$N" -le 300 ]; then EXTRA=200
  else EXTRA=60; fi
  D="$OUT/n$N"; rm -rf "$D"; mkdir -p "$D"
  python3 "$HERE/gen_world_ini.py" "$N" "$EXTRA" "$D/world" > "$D/simul_landmarks_$N.ini" 2> "$D/world_info.txt"
  cat "$D/world_info.txt"
  (cd "$D" && simul-landmarks "simul_landmarks_$N.ini" > simul.log 2>&1 </dev/null)
  # Landmark ground truth -> CSV (x,y); columns of the MRPT file: x y z ... ID
  awk 'BEGIN{print "x,y"} !/^%/ && NF>=3 {print $1","$2}' \
    "$D/world/world_$N.rawlog_ground_truth.txt" > "$HERE/results/world_${N}_landmarks.csv"
  echo "  mean landmarks in sensor range per step: $(awk '/landmarks in sight/{s+=$1;n++} END{printf "%.2f", s/n}' "$D/simul.log")"
  load0=$(cut -d' ' -f1 /proc/loadavg)
  # Run kf-slam in the background (taskset execs, so $! is kf-slam's pid) and sample its
  # CPU time (utime, stime in clock ticks) with the local time of day used by its log.
  (cd "$D" && exec "${PIN[@]}" kf-slam "$HERE/kf-slam_2d_bench.ini" "world/world_$N.rawlog" > kf-slam.log 2>&1 </dev/null) &
  KPID=$!
  t0=$(date +%s.%N)
  : > "$D/cpu_samples.txt"
  while [ -r /proc/$KPID/stat ] && read -r -a ST < /proc/$KPID/stat 2>/dev/null; do
    [ "${ST[2]}" = Z ] && break
    echo "$(date +%H:%M:%S.%N) ${ST[13]} ${ST[14]}" >> "$D/cpu_samples.txt"
    sleep 0.1
  done
  wait $KPID
  t1=$(date +%s.%N)
  load1=$(cut -d' ' -f1 /proc/loadavg)
  echo "  kf-slam: $(echo "$t1 - $t0" | bc) s wall; loadavg ${load0} -> ${load1}"
  python3 "$HERE/parse_log.py" "$D/kf-slam.log" --cpu "$D/cpu_samples.txt" \
    --csv "$HERE/results/steps_$N.csv" > "$D/timing.txt"
  # Observations per step over the measured (full-map) window, from simul-landmarks' output.
  FIRST=$(grep -o 'first_step_at_full=[0-9]*' "$D/timing.txt" | cut -d= -f2)
  OBSM=$(awk -v f="$FIRST" '/Generating step/{k=$3+0} /in sight/{if(k>=f){s+=$1;n++}} END{printf "%.2f", s/n}' "$D/simul.log")
  sed -i "1s/\$/ obs_per_step=$OBSM/" "$D/timing.txt"
  sed -n '/MRPT CTimeLogger report/,$p' "$D/kf-slam.log" > "$D/profiler.txt"
  echo "$N $(head -1 "$D/timing.txt") loadavg=${load0}->${load1}" >> "$OUT/summary.txt"
  echo "$(date -u +%FT%TZ) $N $(head -1 "$D/timing.txt" | sed "s|log=$OUT/|log=|") loadavg=${load0}->${load1}" >> "$HERE/results/runs.txt"
done

# Table over all runs so far (latest per N).
{
  cat "$OUT/header.txt"
  echo
  printf '%-8s %-10s %-10s %-7s %-8s %-13s %-12s %-12s %-10s %-10s %s\n' N_target N_in_state first_full steps obs/step wall_ms_med wall_ms_min upd_ms_med cpu_ms cpu_share loadavg
  awk '{N=$1; delete v; for(i=2;i<=NF;i++){split($i,kv,"="); v[kv[1]]=kv[2]}
        line[N]=sprintf("%-8s %-10s %-10s %-7s %-8s %-13s %-12s %-12s %-10s %-10s %s", N, v["n_mean"], v["first_step_at_full"], v["steps_measured"], v["obs_per_step"], v["wall_ms_median"], v["wall_ms_min"], v["upd_ms_median"], v["cpu_ms_per_step"], v["cpu_share"], v["loadavg"])}
       END{for (n in line) print line[n]}' "$OUT/summary.txt" | sort -n
  echo
  echo "Steps counted: those with the state at >= 98% of its final landmark count (after the first lap)."
  echo "wall_ms_med/min: time between consecutive kf-slam 'Step k' log lines (median/min);"
  echo "upd_ms_med: the filter's own 'Upd' time (K, x and P update); cpu_ms: kf-slam CPU time"
  echo "(user+sys) over those steps / steps; cpu_share = CPU time / wall time in that window"
  echo "(< 1 means other processes were taking the pinned core)."
} | tee "$HERE/results/table.txt"
