#!/usr/bin/env python3
"""Reference optimum of a 2D g2o pose graph, solved with GTSAM.

Solver: GTSAM (Dellaert et al., https://gtsam.org). Used to check that fleetmap's
`slam::posegraph` reaches the same optimum (docs/posegraph-results.md); it is a
reference only, not a product dependency.

* Graph and initial values from `gtsam.readG2o(path, False)`: BetweenFactorPose2
  per EDGE_SE2 with the file's information matrix. Files without VERTEX_SE2 lines
  (CSAIL, manhattan) are initialized by composing the odometry edges i -> i+1.
* The first pose (smallest key) is fixed with a PriorFactorPose2 at its initial
  value (sigma 1e-6 m / rad), the gauge that fleetmap holds fixed.
* Levenberg-Marquardt and Gauss-Newton with tight tolerances (relative and
  absolute error decrease 1e-12, at most 200 iterations).

chi2 is 2 x GTSAM's error summed over the between factors only (GTSAM's error is
0.5 * sum e^T Omega e), so the prior does not enter; chi2_with_prior is reported too.

Usage: python3 tools/gtsam_posegraph.py FILE.g2o [--algorithm lm|gn|both]
Prints one JSON object per algorithm (one line each).
"""
import argparse
import json
import time

import gtsam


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


def between_chi2(graph, values):
    return 2.0 * sum(graph.at(f).error(values) for f in range(graph.size()))


def solve(path, algorithm):
    graph, initial = load(path)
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
    args = parser.parse_args()
    for algorithm in (["lm", "gn"] if args.algorithm == "both" else [args.algorithm]):
        print(json.dumps(solve(args.path, algorithm)))


if __name__ == "__main__":
    main()
