#!/usr/bin/env python3
"""Reference optimum of a 2D g2o pose graph, solved with GTSAM.

Solver: GTSAM (Dellaert et al., https://gtsam.org). Used to check that fleetmap's
`slam::posegraph` reaches the same optimum (docs/BENCHMARKS.md, "Pose-graph optimization"); it is a
reference only, not a product dependency.

* Graph and initial values from `gtsam.readG2o(path, False)`: BetweenFactorPose2
  per EDGE_SE2 with the file's information matrix. Files without VERTEX_SE2 lines
  (CSAIL, manhattan) are initialized by composing the odometry edges i -> i+1.
* Two error definitions (--error):
  - `logmap`: GTSAM's own BetweenFactorPose2, e = Logmap(Z^-1 Xi^-1 Xj), the SE(2)
    logarithm (GTSAM 4.3 measures Pose2 errors in exponential coordinates).
  - `t2v`: a CustomFactor with g2o's error e = t2v(Z^-1 Xi^-1 Xj) = (x, y, theta) of
    that pose (Grisetti et al., "A tutorial on graph-based SLAM", 2010) -- the cost
    fleetmap minimizes, so its optimum is directly comparable. Its Jacobians are
    written out below and checked against finite differences on every run.
  The two errors agree to first order, so their optima differ slightly (~1e-5
  relative in chi2 on intel).
* The first pose (smallest key) is fixed with a PriorFactorPose2 at its initial
  value (sigma 1e-6 m / rad), the gauge that fleetmap holds fixed.
* Levenberg-Marquardt and Gauss-Newton with tight tolerances (relative and
  absolute error decrease 1e-12, at most 200 iterations).

chi2 is 2 x GTSAM's error summed over the between factors only (GTSAM's error is
0.5 * sum e^T Omega e), so the prior does not enter; chi2_with_prior is reported too.

Usage: python3 tools/gtsam_posegraph.py FILE.g2o [--algorithm lm|gn|both] [--error t2v|logmap|both]
Prints one JSON object per (error, algorithm) pair, one line each.
"""
import argparse
import json
import time

import gtsam
import numpy as np


def load(path):
    graph, initial = gtsam.readG2o(path, False)
    if initial.size() == 0 or any(
        not initial.exists(k) for f in range(graph.size()) for k in graph.at(f).keys()
    ):
        initial = chain_odometry(graph, initial)
    return graph, initial


def chain_odometry(graph, initial):
    """Places poses without an initial value by composing odometry edges i -> i+1."""
    values = gtsam.Values(initial)
    odometry = {}
    for f in range(graph.size()):
        factor = graph.at(f)
        i, j = factor.keys()
        if j == i + 1:
            odometry[i] = factor.measured()
    keys = sorted({k for f in range(graph.size()) for k in graph.at(f).keys()})
    if not values.exists(keys[0]):
        values.insert(keys[0], gtsam.Pose2())
    for k in keys[1:]:
        if not values.exists(k):
            values.insert(k, values.atPose2(k - 1).compose(odometry[k - 1]))
    return values


def t2v_error(z, xi, xj):
    """e = t2v(Z^-1 Xi^-1 Xj) and its Jacobians in GTSAM's Pose2 tangent space
    (X (+) d = X * Exp(d), d = (dx, dy, dtheta) in the body frame).

    With P = Z^-1 Xi^-1 Xj = (R_p, t_p), S = [[0, -1], [1, 0]]:
      de/dd_j = [[R_p, 0], [0, 1]]                  (P Exp(d) = (t_p + R_p d_t, th_p + d_th))
      de/dd_i = -[[R_z^T, R_z^T S t_z + S t_p], [0, 1]]
    since Xi Exp(d) gives P' = (Z^-1 Exp(-d) Z) P, and Z^-1 Exp(e) Z is to first order
    the pose (R_z^T (e_t + e_th S t_z), e_th).
    """
    p = z.inverse().compose(xi.between(xj))
    e = np.array([p.x(), p.y(), p.theta()])
    s = np.array([[0.0, -1.0], [1.0, 0.0]])
    rz_t = z.rotation().matrix().T
    tz = np.array([z.x(), z.y()])
    tp = np.array([p.x(), p.y()])
    h_i = np.zeros((3, 3))
    h_i[:2, :2] = -rz_t
    h_i[:2, 2] = -(rz_t @ s @ tz + s @ tp)
    h_i[2, 2] = -1.0
    h_j = np.eye(3)
    h_j[:2, :2] = p.rotation().matrix()
    return e, h_i, h_j


def check_t2v_jacobians():
    """Central differences through Pose2.retract, on a few arbitrary poses."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        z, xi, xj = (gtsam.Pose2(*rng.uniform(-3, 3, 3)) for _ in range(3))
        _, h_i, h_j = t2v_error(z, xi, xj)
        for analytic, which in ((h_i, 0), (h_j, 1)):
            numeric = np.zeros((3, 3))
            for k in range(3):
                d = np.zeros(3)
                d[k] = 1e-6
                args_p = [xi, xj]
                args_m = [xi, xj]
                args_p[which] = args_p[which].retract(d)
                args_m[which] = args_m[which].retract(-d)
                ep = t2v_error(z, *args_p)[0]
                em = t2v_error(z, *args_m)[0]
                diff = ep - em
                diff[2] = (diff[2] + np.pi) % (2 * np.pi) - np.pi
                numeric[:, k] = diff / 2e-6
            assert np.abs(analytic - numeric).max() < 1e-6, (which, analytic, numeric)


def t2v_graph(graph):
    """The same edges as CustomFactors with the t2v error."""
    out = gtsam.NonlinearFactorGraph()
    for f in range(graph.size()):
        factor = graph.at(f)
        i, j = factor.keys()
        z = factor.measured()

        def error(this, values, jacobians, z=z):
            key_i, key_j = this.keys()
            e, h_i, h_j = t2v_error(z, values.atPose2(key_i), values.atPose2(key_j))
            if jacobians is not None:
                jacobians[0] = h_i
                jacobians[1] = h_j
            return e

        out.add(gtsam.CustomFactor(factor.noiseModel(), [i, j], error))
    return out


def between_chi2(graph, values):
    return 2.0 * sum(graph.at(f).error(values) for f in range(graph.size()))


def solve(path, algorithm, error):
    graph, initial = load(path)
    if error == "t2v":
        graph = t2v_graph(graph)
    first = min(initial.keys())
    with_prior = gtsam.NonlinearFactorGraph(graph)
    with_prior.add(
        gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
    )
    if algorithm == "lm":
        params = gtsam.LevenbergMarquardtParams()
    else:
        params = gtsam.GaussNewtonParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(200)
    start = time.perf_counter()
    if algorithm == "lm":
        optimizer = gtsam.LevenbergMarquardtOptimizer(with_prior, initial, params)
    else:
        optimizer = gtsam.GaussNewtonOptimizer(with_prior, initial, params)
    result = optimizer.optimize()
    elapsed = time.perf_counter() - start
    return {
        "file": path,
        "solver": "gtsam",
        "algorithm": algorithm,
        "error": error,
        "vertices": initial.size(),
        "edges": graph.size(),
        "initial_chi2": between_chi2(graph, initial),
        "final_chi2": between_chi2(graph, result),
        "final_chi2_with_prior": 2.0 * with_prior.error(result),
        "iterations": optimizer.iterations(),
        "time_s": elapsed,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("path")
    parser.add_argument("--algorithm", choices=["lm", "gn", "both"], default="both")
    parser.add_argument("--error", choices=["t2v", "logmap", "both"], default="both")
    args = parser.parse_args()
    check_t2v_jacobians()
    for error in (["t2v", "logmap"] if args.error == "both" else [args.error]):
        for algorithm in (["lm", "gn"] if args.algorithm == "both" else [args.algorithm]):
            print(json.dumps(solve(args.path, algorithm, error)), flush=True)


if __name__ == "__main__":
    main()
