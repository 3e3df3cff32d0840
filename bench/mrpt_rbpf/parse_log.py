#!/usr/bin/env python3
"""Per-update timing of one rbpf-slam run, from its console log (verbosity_level = DEBUG).

rbpf-slam prints, for every rawlog entry (action + sensory frame), the filter's messages and
then one line with the wall time of processActionObservation(), followed by the header of the
next entry:

    [CMetricMapBuilderRBPF] New pose=...        <- only if the particle filter ran
    New ESS:...
    ...
    Map building executed in X ms
    ------------- STEP k ----------------

An *update* is a step whose block has "New pose=": the filter ran (prediction, weighting,
resampling, map insertion). Steps below the localize thresholds only accumulate odometry
(~0.01 ms) and are counted as scans but not as updates.

usage: parse_log.py RBPF_STDOUT TIME_V_STDERR LABEL   -> one JSON object on stdout
"""

import json
import math
import re
import sys

EXECUTED = re.compile(r"Map building executed in ([0-9.]+)ms")
TOTAL = re.compile(r"\*\*END\*\* \(total time: ([0-9.]+) sec\)")


def percentile(sorted_values, p):
    """Nearest-rank percentile (the value below which p% of the updates fall)."""
    if not sorted_values:
        return float("nan")
    rank = max(1, math.ceil(p / 100.0 * len(sorted_values)))
    return sorted_values[rank - 1]


def main():
    log_path, time_path, label = sys.argv[1], sys.argv[2], sys.argv[3]
    steps = []  # (updated, ms), one per rawlog entry
    updated, end_s = False, None
    with open(log_path, errors="replace") as log:
        for line in log:
            if "New pose=" in line:
                updated = True
            m = EXECUTED.search(line)
            if m:
                steps.append((updated, float(m.group(1))))
                updated = False
            m = TOTAL.search(line)
            if m:
                end_s = float(m.group(1))
    updates = sorted(ms for u, ms in steps if u)
    all_ms = sum(ms for _, ms in steps)

    time_v = {}
    with open(time_path, errors="replace") as f:
        for line in f:
            key, _, value = line.strip().partition(": ")
            time_v[key] = value
    cpu_s = float(time_v.get("User time (seconds)", "nan")) + float(time_v.get("System time (seconds)", "nan"))
    result = {
        "label": label,
        "scans": len(steps),
        "updates": len(updates),
        "ms_per_update_mean": sum(updates) / len(updates) if updates else float("nan"),
        "ms_per_update_median": percentile(updates, 50),
        "ms_per_update_p99": percentile(updates, 99),
        "ms_per_update_max": updates[-1] if updates else float("nan"),
        "processing_s": all_ms / 1000.0,
        "scans_per_s": len(steps) / (all_ms / 1000.0) if all_ms > 0 else float("nan"),
        "rbpf_total_s": end_s,
        "process_cpu_s": cpu_s,
        "cpu_ms_per_update": 1000.0 * cpu_s / len(updates) if updates else float("nan"),
        "wall": time_v.get("Elapsed (wall clock) time (h:mm:ss or m:ss)"),
        "cpu_percent": time_v.get("Percent of CPU this job got"),
        "peak_rss_mib": int(time_v.get("Maximum resident set size (kbytes)", "0")) / 1024.0,
        "exit_status": time_v.get("Exit status"),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
