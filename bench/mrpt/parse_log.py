#!/usr/bin/env python3
"""Per-step timing from a kf-slam log (MRPT 2.5.8, verbosity_level = LVL_DEBUG).

Per step k kf-slam prints (timestamps have 0.1 ms resolution):
  [hh:mm:ss.ssss|DEBUG|CKalmanFilterCapable] [KF] n LMs | Pr: a ms | Pr.Obs: b ms | Obs.DA: c ms | Upd: d ms
  [...|INFO |KFSLAMApp] # of landmarks in the map: n
  [...|INFO |KFSLAMApp] Step k - Rawlog entries processed: e
wall(k) = t(Step k) - t(Step k-1): everything kf-slam does for one step (read one
rawlog entry, processActionObservation = predict + batched update + new-landmark
insertion, getCurrentState() copy of the full covariance, logging).
upd(k) = the filter's own "Upd" time (build K = P H^T S^-1, update x, P <- (I-KH) P).

cpu(window) = CPU time (user+sys, from /proc/PID/stat sampled every ~0.1 s by run.sh)
consumed by kf-slam over the full-map window divided by the steps in it; robust to
other processes competing for the core, unlike wall time.

usage: parse_log.py LOG [--cpu SAMPLES] [--csv STEPS_CSV] [--full-frac 0.98] [--bins 8]
Prints a summary line for steps whose state holds >= full_frac * final landmarks,
and a coarse curve (ms/step versus landmarks in the state) over the whole run.
"""
import re
import statistics as st
import sys

args = sys.argv[1:]
log = args[0]
full_frac = float(args[args.index("--full-frac") + 1]) if "--full-frac" in args else 0.98
nbins = int(args[args.index("--bins") + 1]) if "--bins" in args else 8
cpu_file = args[args.index("--cpu") + 1] if "--cpu" in args else None
csv_file = args[args.index("--csv") + 1] if "--csv" in args else None

ts = re.compile(r"^\[(\d+):(\d+):(\d+\.\d+)\|")
kf = re.compile(r"\[KF\] (\d+) LMs \| Pr: ([\d.]+)ms \| Pr.Obs: ([\d.]+)ms \| Obs.DA: ([\d.]+)ms \| Upd: ([\d.]+)ms")
lm = re.compile(r"# of landmarks in the map: (\d+)")
stp = re.compile(r"Step (\d+) - Rawlog entries processed")

def t_of(line):
    m = ts.match(line)
    h, mi, s = int(m.group(1)), int(m.group(2)), float(m.group(3))
    return h * 3600 + mi * 60 + s

steps = []  # (step, t, n, upd_ms, kf_sum_ms)
cur_n, cur_upd, cur_kf = None, None, None
for line in open(log, errors="replace"):
    m = kf.search(line)
    if m:
        cur_upd = float(m.group(5))
        cur_kf = sum(float(m.group(i)) for i in range(2, 6))
        continue
    m = lm.search(line)
    if m:
        cur_n = int(m.group(1))
        continue
    m = stp.search(line)
    if m and ts.match(line):
        steps.append((int(m.group(1)), t_of(line), cur_n, cur_upd, cur_kf))

rows = []
for (k0, t0, *_), (k1, t1, n1, upd1, kf1) in zip(steps, steps[1:]):
    dt = t1 - t0
    if dt < -43200:  # midnight wrap
        dt += 86400
    rows.append((k1, n1, 1e3 * dt, upd1, kf1))

if csv_file:
    with open(csv_file, "w") as f:
        f.write("step,landmarks_in_state,wall_ms,kf_upd_ms\n")
        for k, n, w, u, _ in rows:
            f.write(f"{k},{n},{w:.1f},{u:.2f}\n")

n_final = rows[-1][1]
full = [r for r in rows if r[1] >= full_frac * n_final]
wall = [r[2] for r in full]
upd = [r[3] for r in full]
first_full = full[0][0] if full else None
total_s = steps[-1][1] - steps[0][1]
cpu_txt = ""
if cpu_file and full:
    import bisect
    tck = 100.0  # USER_HZ (CLK_TCK) on Linux
    samples = []
    for line in open(cpu_file):
        f = line.split()
        if len(f) < 3:
            continue
        hh, mm, ss = f[0].split(":")
        samples.append((int(hh) * 3600 + int(mm) * 60 + float(ss), (int(f[1]) + int(f[2])) / tck))
    samples.sort()
    st_times = [t for (_, t, *_) in steps]
    step_of = {k: t for (k, t, *_) in steps}
    # window: from the end of the step before the first full step to the last step
    t_a = step_of.get(full[0][0] - 1, full[0][0])
    t_b = steps[-1][1]
    inside = [x for x in samples if t_a <= x[0] <= t_b]
    if len(inside) >= 2:
        (ta, ca), (tb, cb) = inside[0], inside[-1]
        nsteps = bisect.bisect_right(st_times, tb) - bisect.bisect_right(st_times, ta)
        if nsteps > 0:
            cpu_txt = (f" cpu_ms_per_step={1e3 * (cb - ca) / nsteps:.2f} cpu_steps={nsteps} "
                       f"cpu_share={(cb - ca) / (tb - ta):.2f}")
print(f"SUMMARY log={log} n_final={n_final} first_step_at_full={first_full} "
      f"steps_measured={len(full)} n_mean={st.mean(r[1] for r in full):.0f} "
      f"wall_ms_median={st.median(wall):.2f} wall_ms_mean={st.mean(wall):.2f} "
      f"wall_ms_min={min(wall):.2f} upd_ms_median={st.median(upd):.2f} "
      f"total_run_s={total_s:.1f}{cpu_txt}")
# Coarse curve over the whole run (landmark-count bins).
lo = min(r[1] for r in rows)
edges = [lo + (n_final - lo) * i / nbins for i in range(nbins + 1)]
print("CURVE  n_range        steps  wall_ms_median  upd_ms_median")
for a, b in zip(edges, edges[1:]):
    sel = [r for r in rows if a <= r[1] < b or (b == n_final and r[1] == b)]
    if sel:
        print(f"CURVE  {int(a):5d}-{int(b):<5d}  {len(sel):6d}  {st.median(r[2] for r in sel):14.2f}  "
              f"{st.median(r[3] for r in sel):13.2f}")
