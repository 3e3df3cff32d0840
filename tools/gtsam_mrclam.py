#!/usr/bin/env python3
"""Single-robot batch SLAM reference on UTIAS MR.CLAM, solved with GTSAM.

Dataset: K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, "The UTIAS
Multi-Robot Cooperative Localization and Mapping Dataset", IJRR 30(8), 2011.
Solver:  GTSAM (Dellaert et al., https://gtsam.org), Levenberg-Marquardt.

This is a *reference* for comparing fleetmap's filters against a batch optimum;
it is not part of the product. Graph:

* Pose2 variables on a 0.2 s grid from t0 = max(first odometry, first ground
  truth) to the last odometry time (plus, by default, one pose at each distinct
  landmark-measurement time, so measurements are not smeared in time; with
  --nearest they are attached to the nearest grid pose instead, <= 0.1 s off).
* BetweenFactorPose2 from the velocity commands (v, w) integrated exactly
  (piecewise-constant commands, midpoint heading) between consecutive pose
  times; sigma = (0.0077, 0.0014, 0.0157) * sqrt(dt)  (x, y, theta; robot frame).
* PriorFactorPose2 on the first pose from ground truth (sigma 1 mm / 1 mrad).
* BearingRangeFactor2D per landmark sighting (subjects 6-20 via Barcodes.dat;
  robots 1-5 and unknown barcodes dropped); range sigma 0.066 + 0.02 r m,
  bearing sigma 0.0083 rad, Huber loss k = 1.345 (on the whitened residual).
* Point2 landmarks initialised from their first sighting.
* Initial estimate from an incremental iSAM2 pass (50 poses at a time, new
  poses chained by odometry): batch LM started from raw dead reckoning stops in
  a local minimum for robot 3 (ATE 0.69 m instead of 0.13 m). The reported
  optimum is then a full batch Levenberg-Marquardt solve of the whole graph.  All noise values are the fitted ones in
  /work/shared/data/README.md; nothing is tuned per robot.

Metrics (no alignment): ATE = RMSE of grid-pose positions against ground truth
linearly interpolated at the grid times (grid times outside ground-truth
coverage are skipped: robot 1's Vicon track ends early); landmark RMSE against
Landmark_Groundtruth.dat over the landmarks the robot saw.

Usage: python3 tools/gtsam_mrclam.py --path DIR --robot K [--nearest] [--json]
"""
import argparse
import json
import os
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

GRID = 0.2                                    # s
ODO_SIGMA = np.array([0.0077, 0.0014, 0.0157])  # per sqrt(s): x, y, theta
RANGE_SIGMA = (0.066, 0.02)                   # sigma_r = a + b * r
BEARING_SIGMA = 0.0083                        # rad
HUBER_K = 1.345
CHUNK_POSES = 50                              # iSAM2 initialisation step (50 poses, <= 10 s)
MERGE_EPS = 0.005                             # s: measurement time this close to a grid time uses it


def load(path, name):
    """Whitespace table with '#' header lines (LF or CRLF)."""
    return np.loadtxt(os.path.join(path, name), comments="#", ndmin=2)


def dead_reckon(odo, t0, pose0, times):
    """Integrate piecewise-constant (v, w) from pose0 at t0; return poses at `times`."""
    odo = odo[np.argsort(odo[:, 0], kind="stable")]
    ts = np.union1d(odo[:, 0][(odo[:, 0] > t0) & (odo[:, 0] < times[-1])], times)
    ts = np.union1d([t0], ts)
    idx = np.clip(np.searchsorted(odo[:, 0], ts[:-1], side="right") - 1, 0, None)
    v, w, dt = odo[idx, 1], odo[idx, 2], np.diff(ts)
    dth = w * dt
    th = pose0[2] + np.concatenate([[0.0], np.cumsum(dth)])
    mid = th[:-1] + dth / 2
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(v * dt * np.cos(mid))])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(v * dt * np.sin(mid))])
    k = np.searchsorted(ts, times)
    return np.column_stack([x[k], y[k], th[k]])


def run(path, robot, nearest=False):
    wall0 = time.perf_counter()
    odo = load(path, f"Robot{robot}_Odometry.dat")
    meas = load(path, f"Robot{robot}_Measurement.dat")
    gt = load(path, f"Robot{robot}_Groundtruth.dat")
    gt = gt[np.argsort(gt[:, 0], kind="stable")]
    bar = {int(b): int(s) for s, b in load(path, "Barcodes.dat")}
    lm_gt = {int(r[0]): r[1:3] for r in load(path, "Landmark_Groundtruth.dat")}

    t0 = max(odo[:, 0].min(), gt[0, 0])
    t_end = odo[:, 0].max()
    grid = t0 + GRID * np.arange(int(np.floor((t_end - t0) / GRID)) + 1)

    # Landmark measurements in [t0, t_end], subjects 6-20 only.
    subj = np.array([bar.get(int(b), -1) for b in meas[:, 1]])
    keep = (subj >= 6) & (subj <= 20) & (meas[:, 0] >= t0) & (meas[:, 0] <= grid[-1])
    meas, subj = meas[keep], subj[keep]

    # Pose times: the grid, plus distinct measurement times not within MERGE_EPS of it.
    if nearest:
        times = grid
        m_time = grid[np.clip(np.rint((meas[:, 0] - t0) / GRID).astype(int), 0, len(grid) - 1)]
    else:
        mt = meas[:, 0]
        near = grid[np.clip(np.rint((mt - t0) / GRID).astype(int), 0, len(grid) - 1)]
        m_time = np.where(np.abs(mt - near) < MERGE_EPS, near, mt)
        times = np.union1d(grid, m_time)
    m_idx = np.searchsorted(times, m_time)
    g_idx = np.searchsorted(times, grid)

    pose0 = np.array([np.interp(t0, gt[:, 0], gt[:, i]) for i in (1, 2)] +
                     [np.interp(t0, gt[:, 0], np.unwrap(gt[:, 3]))])
    dr = dead_reckon(odo, t0, pose0, times)
    dr_pose = [gtsam.Pose2(*p) for p in dr]

    # Factors in time order: (index of the newest pose involved, factor).
    factors = [(0, gtsam.PriorFactorPose2(X(0), dr_pose[0], gtsam.noiseModel.Diagonal.Sigmas(
        np.array([1e-3, 1e-3, 1e-3]))))]
    odo_delta = [None] + [dr_pose[i - 1].between(dr_pose[i]) for i in range(1, len(times))]
    for i in range(1, len(times)):
        s = ODO_SIGMA * np.sqrt(times[i] - times[i - 1])
        factors.append((i, gtsam.BetweenFactorPose2(X(i - 1), X(i), odo_delta[i],
                                                    gtsam.noiseModel.Diagonal.Sigmas(s))))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
    sighting = {}                                 # (pose index, r, b) of first sighting
    for (_, _, r, b), s, i in zip(meas, subj, m_idx):
        sighting.setdefault(int(s), (int(i), r, b))
        sig = np.array([BEARING_SIGMA, RANGE_SIGMA[0] + RANGE_SIGMA[1] * r])
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sig))
        factors.append((int(i), gtsam.BearingRangeFactor2D(X(int(i)), L(int(s)),
                                                           gtsam.Rot2.fromAngle(b), r, noise)))
    factors.sort(key=lambda f: f[0])              # stable: odometry before sightings

    # Initial estimate: dead reckoning from the ground-truth start drifts metres
    # (robot 3: 4 m), and batch LM from it stops in a local minimum. So first run
    # iSAM2 over the data in CHUNK_POSES-pose pieces, each new pose chained by odometry
    # from the current estimate and each landmark placed from its first sighting.
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    isam, cur, fi = gtsam.ISAM2(), None, 0
    for lo in range(0, len(times), CHUNK_POSES):
        hi = min(lo + CHUNK_POSES, len(times))
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        prev = dr_pose[0] if lo == 0 else cur.atPose2(X(lo - 1))
        for i in range(lo, hi):
            prev = prev if i == 0 else prev.compose(odo_delta[i])
            v.insert(X(i), prev)
        while fi < len(factors) and factors[fi][0] < hi:
            f = factors[fi][1]
            g.add(f)
            for key in f.keys():
                if gtsam.Symbol(key).chr() == ord("l") and not init.exists(key) and not v.exists(key):
                    i, r, b = sighting[gtsam.Symbol(key).index()]
                    pose = v.atPose2(X(i)) if v.exists(X(i)) else cur.atPose2(X(i))
                    v.insert(key, pose.transformFrom(gtsam.Point2(r * np.cos(b), r * np.sin(b))))
            fi += 1
        isam.update(g, v)
        cur = isam.calculateEstimate()
        graph.push_back(g)
        init.insert(v)
    init = cur

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    t_opt = time.perf_counter()
    est = opt.optimize()
    t_opt = time.perf_counter() - t_opt

    # Metrics, no alignment; only grid times inside ground-truth coverage.
    ok = (grid >= gt[0, 0]) & (grid <= gt[-1, 0])
    ref = np.column_stack([np.interp(grid[ok], gt[:, 0], gt[:, i]) for i in (1, 2)])
    xy = np.array([est.atPose2(X(int(i))).translation() for i in g_idx[ok]])
    lms = sorted(s for s in range(6, 21) if est.exists(L(s)))
    lm_err = [np.linalg.norm(est.atPoint2(L(s)) - lm_gt[s]) for s in lms]
    rmse = lambda e: float(np.sqrt(np.mean(np.square(e))))
    return {
        "robot": robot,
        "attach": "nearest-grid" if nearest else "pose-at-measurement-time",
        "ate_m": rmse(np.linalg.norm(xy - ref, axis=1)),
        "dead_reckoning_ate_m": rmse(np.linalg.norm(dr[g_idx[ok], :2] - ref, axis=1)),
        "landmark_rmse_m": rmse(lm_err),
        "poses": len(times), "grid_poses": len(grid), "ate_samples": int(ok.sum()),
        "landmarks": len(lms), "measurements": len(meas), "factors": graph.size(),
        "initial_error": graph.error(init), "final_error": graph.error(est),
        "iterations": opt.iterations(),
        "optimize_s": t_opt, "wall_s": time.perf_counter() - wall0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--path", required=True, help="MRCLAM_DatasetN directory")
    ap.add_argument("--robot", type=int, required=True, choices=range(1, 6))
    ap.add_argument("--nearest", action="store_true",
                    help="attach measurements to the nearest 0.2 s grid pose")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args()
    res = run(a.path, a.robot, a.nearest)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:22s} {v:.4f}" if isinstance(v, float) else f"{k:22s} {v}")


if __name__ == "__main__":
    main()
