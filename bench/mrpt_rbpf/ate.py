#!/usr/bin/env python3
"""Sanity check of an rbpf-slam run: position error of its estimated path against the
corrected poses (the reference trajectory written by carmen_to_rawlog --ground-truth).

rbpf-slam starts at the origin with heading 0, so the reference is expressed in the frame of
its first pose (no fitting). The estimate is MRPT's `log_estimated_path.txt` (the filter's
mean pose after each rawlog entry, not the smoothed best-particle path).

usage: ate.py GROUND_TRUTH.txt log_estimated_path.txt   -> one JSON object on stdout
"""

import json
import math
import sys


def main():
    gt = [tuple(map(float, l.split()[2:5])) for l in open(sys.argv[1]) if not l.startswith("#")]
    est = {}
    for line in open(sys.argv[2]):
        if line.startswith("%") or not line.strip():
            continue
        t = line.split()
        est[int(t[0])] = (float(t[1]), float(t[2]))
    x0, y0, t0 = gt[0]
    c, s = math.cos(t0), math.sin(t0)
    errors = []
    for i, (x, y) in sorted(est.items()):
        if i >= len(gt):
            break
        dx, dy = gt[i][0] - x0, gt[i][1] - y0
        errors.append(math.hypot(x - (c * dx + s * dy), y - (-s * dx + c * dy)))
    n = len(errors)
    print(json.dumps({
        "poses": n,
        "ate_rmse_m": math.sqrt(sum(e * e for e in errors) / n) if n else float("nan"),
        "max_error_m": max(errors) if n else float("nan"),
        "final_error_m": errors[-1] if n else float("nan"),
    }))


if __name__ == "__main__":
    main()
