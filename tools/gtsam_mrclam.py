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

With --joint, all five robots go into one graph (see run_joint): the batch optimum
that fleetmap-server eval compares its fused map with.

Usage: python3 tools/gtsam_mrclam.py --path DIR (--robot K | --joint [--sightings]) [--nearest] [--json]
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
ROBOT_RANGE_SIGMA = 0.095                     # m, robot-robot sightings (--joint --sightings)
ROBOT_BEARING_SIGMA = 0.0066                  # rad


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


def robot_problem(path, robot, nearest, pose_key):
    """One robot's factors, in time order, with what initialisation and scoring need.

    `pose_key(i)` is the key of the robot's i-th pose (X(i) alone; one symbol letter per
    robot in the joint problem). Landmarks are L(subject), shared by every robot.
    """
    odo = load(path, f"Robot{robot}_Odometry.dat")
    meas = load(path, f"Robot{robot}_Measurement.dat")
    gt = load(path, f"Robot{robot}_Groundtruth.dat")
    gt = gt[np.argsort(gt[:, 0], kind="stable")]
    bar = {int(b): int(s) for s, b in load(path, "Barcodes.dat")}

    t0 = max(odo[:, 0].min(), gt[0, 0])
    t_end = odo[:, 0].max()
    grid = t0 + GRID * np.arange(int(np.floor((t_end - t0) / GRID)) + 1)

    # Landmark measurements in [t0, t_end], subjects 6-20 only; robot sightings (1-5) apart.
    all_subj = np.array([bar.get(int(b), -1) for b in meas[:, 1]])
    in_time = (meas[:, 0] >= t0) & (meas[:, 0] <= grid[-1])
    robot_rows = meas[in_time & (all_subj >= 1) & (all_subj <= 5)]
    robot_subj = all_subj[in_time & (all_subj >= 1) & (all_subj <= 5)]
    keep = (all_subj >= 6) & (all_subj <= 20) & in_time
    meas, subj = meas[keep], all_subj[keep]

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
    prior = gtsam.PriorFactorPose2(pose_key(0), dr_pose[0], gtsam.noiseModel.Diagonal.Sigmas(
        np.array([1e-3, 1e-3, 1e-3])))
    factors = [(0, prior)]
    odo_delta = [None] + [dr_pose[i - 1].between(dr_pose[i]) for i in range(1, len(times))]
    for i in range(1, len(times)):
        s = ODO_SIGMA * np.sqrt(times[i] - times[i - 1])
        factors.append((i, gtsam.BetweenFactorPose2(pose_key(i - 1), pose_key(i), odo_delta[i],
                                                    gtsam.noiseModel.Diagonal.Sigmas(s))))
    huber = gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
    sighting = {}                                 # (pose index, r, b) of first sighting
    for (_, _, r, b), s, i in zip(meas, subj, m_idx):
        sighting.setdefault(int(s), (int(i), r, b))
        sig = np.array([BEARING_SIGMA, RANGE_SIGMA[0] + RANGE_SIGMA[1] * r])
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sig))
        factors.append((int(i), gtsam.BearingRangeFactor2D(pose_key(int(i)), L(int(s)),
                                                           gtsam.Rot2.fromAngle(b), r, noise)))
    factors.sort(key=lambda f: f[0])              # stable: odometry before sightings
    return {
        "robot": robot, "times": times, "grid": grid, "g_idx": g_idx, "gt": gt, "dr": dr,
        "dr_pose": dr_pose, "odo_delta": odo_delta, "factors": factors, "prior": prior,
        "sighting": sighting, "measurements": len(meas), "pose_key": pose_key,
        "robot_sightings": (robot_rows, robot_subj),
    }


def initialize(pr):
    """iSAM2 estimate of one robot's problem (see the module docs), and its full graph."""
    # Dead reckoning from the ground-truth start drifts metres (robot 3: 4 m), and batch LM
    # from it stops in a local minimum. So first run iSAM2 over the data in CHUNK_POSES-pose
    # pieces, each new pose chained by odometry from the current estimate and each landmark
    # placed from its first sighting.
    key, times, factors = pr["pose_key"], pr["times"], pr["factors"]
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    isam, cur, fi = gtsam.ISAM2(), None, 0
    for lo in range(0, len(times), CHUNK_POSES):
        hi = min(lo + CHUNK_POSES, len(times))
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        prev = pr["dr_pose"][0] if lo == 0 else cur.atPose2(key(lo - 1))
        for i in range(lo, hi):
            prev = prev if i == 0 else prev.compose(pr["odo_delta"][i])
            v.insert(key(i), prev)
        while fi < len(factors) and factors[fi][0] < hi:
            f = factors[fi][1]
            g.add(f)
            for k in f.keys():
                if gtsam.Symbol(k).chr() == ord("l") and not init.exists(k) and not v.exists(k):
                    i, r, b = pr["sighting"][gtsam.Symbol(k).index()]
                    pose = v.atPose2(key(i)) if v.exists(key(i)) else cur.atPose2(key(i))
                    v.insert(k, pose.transformFrom(gtsam.Point2(r * np.cos(b), r * np.sin(b))))
            fi += 1
        isam.update(g, v)
        cur = isam.calculateEstimate()
        graph.push_back(g)
        init.insert(v)
    return graph, cur


def optimize(graph, init):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    t_opt = time.perf_counter()
    est = opt.optimize()
    return est, opt.iterations(), time.perf_counter() - t_opt


def rmse(e):
    return float(np.sqrt(np.mean(np.square(e))))


def ate_of(pr, est, fit=None):
    """Position RMSE at grid times inside ground-truth coverage (after `fit`, if given)."""
    grid, gt, g_idx, key = pr["grid"], pr["gt"], pr["g_idx"], pr["pose_key"]
    ok = (grid >= gt[0, 0]) & (grid <= gt[-1, 0])
    ref = np.column_stack([np.interp(grid[ok], gt[:, 0], gt[:, i]) for i in (1, 2)])
    xy = np.array([est.atPose2(key(int(i))).translation() for i in g_idx[ok]])
    if fit is not None:
        xy = xy @ fit[0].T + fit[1]
    return rmse(np.linalg.norm(xy - ref, axis=1)), ref, ok


def rigid_fit(src, dst):
    """(R, t) minimising sum |R src + t - dst|^2 (Umeyama 1991 / Horn 1987, no scale, 2-D)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    theta = np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b))
    r = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return r, md - r @ ms


def similarity_fit(src, dst):
    """(s, R, t) minimising sum |s R src + t - dst|^2 (Umeyama 1991 with the scale, 2-D)."""
    r, _ = rigid_fit(src, dst)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    s = np.hypot(np.sum(a * b), np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])) / np.sum(a * a)
    return s, r, md - s * r @ ms


def run(path, robot, nearest=False):
    wall0 = time.perf_counter()
    lm_gt = {int(r[0]): r[1:3] for r in load(path, "Landmark_Groundtruth.dat")}
    pr = robot_problem(path, robot, nearest, X)
    graph, init = initialize(pr)
    est, iterations, t_opt = optimize(graph, init)

    # Metrics, no alignment; only grid times inside ground-truth coverage.
    ate, ref, ok = ate_of(pr, est)
    lms = sorted(s for s in range(6, 21) if est.exists(L(s)))
    lm_err = [np.linalg.norm(est.atPoint2(L(s)) - lm_gt[s]) for s in lms]
    return {
        "robot": robot,
        "attach": "nearest-grid" if nearest else "pose-at-measurement-time",
        "ate_m": ate,
        "dead_reckoning_ate_m": rmse(np.linalg.norm(pr["dr"][pr["g_idx"][ok], :2] - ref, axis=1)),
        "landmark_rmse_m": rmse(lm_err),
        "poses": len(pr["times"]), "grid_poses": len(pr["grid"]), "ate_samples": int(ok.sum()),
        "landmarks": len(lms), "measurements": pr["measurements"], "factors": graph.size(),
        "initial_error": graph.error(init), "final_error": graph.error(est),
        "iterations": iterations,
        "optimize_s": t_opt, "wall_s": time.perf_counter() - wall0,
    }


def run_joint(path, nearest=False, sightings=False):
    """All five robots in one graph: shared landmarks L(subject) (known association), each
    robot's own poses; only robot 1's first pose has a prior (it fixes the gauge), the others'
    starts are unknowns. Initial values: each robot's own iSAM2 estimate (started from its
    ground truth, so all are near one frame). Scored after one rigid fit of the landmarks onto
    the survey; the same fit is applied to the trajectories.

    With `sightings`, every robot-robot measurement adds a BearingRangeFactorPose2 between the
    observer's pose at the measurement time and the observed robot's nearest grid pose
    (<= 0.1 s off), sigma 0.095 m / 0.0066 rad (the fitted values of the data README),
    Huber-robust like the landmark factors.
    """
    wall0 = time.perf_counter()
    lm_gt = {int(r[0]): r[1:3] for r in load(path, "Landmark_Groundtruth.dat")}
    problems, init = [], gtsam.Values()
    graph = gtsam.NonlinearFactorGraph()
    for robot in range(1, 6):
        letter = "abcde"[robot - 1]
        pr = robot_problem(path, robot, nearest, lambda i, c=letter: gtsam.symbol(c, i))
        _, est = initialize(pr)
        for i in range(len(pr["times"])):
            init.insert(pr["pose_key"](i), est.atPose2(pr["pose_key"](i)))
        for s in range(6, 21):
            if est.exists(L(s)) and not init.exists(L(s)):
                init.insert(L(s), est.atPoint2(L(s)))
        for _, f in pr["factors"]:
            if f is not pr["prior"] or robot == 1:
                graph.add(f)
        problems.append(pr)
    n_sightings = 0
    if sightings:
        huber = gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K)
        noise = gtsam.noiseModel.Robust.Create(
            huber, gtsam.noiseModel.Diagonal.Sigmas(np.array([ROBOT_BEARING_SIGMA, ROBOT_RANGE_SIGMA])))
        for pr in problems:
            rows, subj = pr["robot_sightings"]
            for (t, _, r, b), s in zip(rows, subj):
                other = problems[int(s) - 1]
                if other is pr:
                    continue
                i = int(np.clip(np.searchsorted(pr["times"], t), 0, len(pr["times"]) - 1))
                if i > 0 and abs(pr["times"][i - 1] - t) < abs(pr["times"][i] - t):
                    i -= 1
                j = int(np.rint((t - other["grid"][0]) / GRID))
                if j < 0 or j >= len(other["grid"]) or abs(other["grid"][j] - t) > GRID / 2 + 1e-9:
                    continue
                graph.add(gtsam.BearingRangeFactorPose2(
                    pr["pose_key"](i), other["pose_key"](int(other["g_idx"][j])),
                    gtsam.Rot2.fromAngle(b), r, noise))
                n_sightings += 1
    est, iterations, t_opt = optimize(graph, init)

    lms = sorted(s for s in range(6, 21) if est.exists(L(s)))
    src = np.array([est.atPoint2(L(s)) for s in lms])
    dst = np.array([lm_gt[s] for s in lms])
    fit = rigid_fit(src, dst)
    lm_err = np.linalg.norm(src @ fit[0].T + fit[1] - dst, axis=1)
    scale, r_s, t_s = similarity_fit(src, dst)
    lm_err_similarity = np.linalg.norm(scale * src @ r_s.T + t_s - dst, axis=1)
    return {
        "mode": "joint",
        "similarity_scale": float(scale),
        "landmark_rmse_similarity_m": rmse(lm_err_similarity),
        "robots": [1, 2, 3, 4, 5],
        "attach": "nearest-grid" if nearest else "pose-at-measurement-time",
        "robot_sightings": n_sightings,
        "landmark_rmse_m": rmse(lm_err),
        "landmark_alignment": "rigid",
        "landmarks": len(lms),
        "ate_m": {f"r{pr['robot']}": ate_of(pr, est, fit)[0] for pr in problems},
        "poses": sum(len(pr["times"]) for pr in problems), "factors": graph.size(),
        "initial_error": graph.error(init), "final_error": graph.error(est),
        "iterations": iterations, "optimize_s": t_opt, "wall_s": time.perf_counter() - wall0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--path", required=True, help="MRCLAM_DatasetN directory")
    ap.add_argument("--robot", type=int, choices=range(1, 6), help="one robot alone")
    ap.add_argument("--joint", action="store_true",
                    help="all five robots in one graph, known associations, unknown starts")
    ap.add_argument("--sightings", action="store_true",
                    help="--joint: add the robot-robot range-bearing measurements")
    ap.add_argument("--nearest", action="store_true",
                    help="attach measurements to the nearest 0.2 s grid pose")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args()
    if a.joint == (a.robot is not None):
        ap.error("give exactly one of --robot K and --joint")
    res = run_joint(a.path, a.nearest, a.sightings) if a.joint else run(a.path, a.robot, a.nearest)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:22s} {v:.4f}" if isinstance(v, float) else f"{k:22s} {v}")


if __name__ == "__main__":
    main()
