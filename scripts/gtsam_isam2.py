#!/usr/bin/env python3
"""GTSAM ISAM2 side of `cargo bench --bench references`.

Reads a g2o pose graph (2D or 3D) whose keyframe LAST is the one the bench
appends, and for two updates of the graph without LAST

  * LAST with its odometry edge from ODOMETRY_FROM only,
  * LAST with every edge touching it (odometry and loop closures),

builds an ISAM2 holding every other factor, plus a tight prior on the
lowest key (the service anchors the oldest keyframe), and times what iSAM2
does for that call: one `ISAM2.update` adding LAST (initial value: its pose
in the file) and its edges, then `marginalCovariance(LAST)`. Two ISAM2
configurations: relinearization disabled (`enableRelinearization` false:
the linearization point stays the file's estimate, as the service
linearizes at the client's estimate and optimizes nothing), and GTSAM's
defaults (relinearization threshold 0.1, every 10th update), after 10
updates without new factors so that the base has settled. Building the base ISAM2 is not timed. Each
repeat builds a fresh base; the median is reported. The process is pinned
to one CPU before GTSAM is imported, as the bench's planning is
single-threaded.

This is the incremental work of iSAM2 only: the service's row also builds
candidates, searches the map and recovers each candidate's relative
marginal with the robot, which iSAM2's `marginalCovariance` does not.

Usage: gtsam_isam2.py GRAPH.g2o --last LAST --odometry-from ODOMETRY_FROM
       [--repeats N]

Output: `key value` lines on stdout: gtsam_version, pinned_cpu, repeats,
base_factors, then odometry_update_seconds, odometry_marginal_seconds,
closure_update_seconds, closure_marginal_seconds without relinearization,
and the same keys prefixed `relinearizing_` with GTSAM's defaults.
Exit status 2 if gtsam cannot be imported (the message says why).
"""

import os
import statistics
import sys
import time


# The same pinning as the marginals comparison (this directory is on the
# path when the script runs).
from gtsam_marginals import pin_to_one_cpu  # noqa: E402


def main(argv):
    args = argv[1:]
    if not args:
        print(__doc__, file=sys.stderr)
        return 1
    path = args[0]
    opts = {"--last": None, "--odometry-from": None, "--repeats": "5"}
    i = 1
    while i < len(args):
        if args[i] not in opts or i + 1 >= len(args):
            print(f"unknown or incomplete argument {args[i]}", file=sys.stderr)
            return 1
        opts[args[i]] = args[i + 1]
        i += 2
    last, odometry_from, repeats = int(opts["--last"]), int(opts["--odometry-from"]), int(opts["--repeats"])
    cpu = pin_to_one_cpu()
    try:
        import gtsam
        import numpy as np
    except ImportError as e:
        print(f"gtsam_isam2: cannot import gtsam: {e}", file=sys.stderr)
        return 2

    is3d = any(line.startswith("VERTEX_SE3") for line in open(path))
    graph, initial = gtsam.readG2o(path, is3d)
    base = gtsam.NonlinearFactorGraph()
    odometry, closures = [], []
    for k in range(graph.size()):
        f = graph.at(k)
        if f is None:
            continue
        keys = list(f.keys())
        if last in keys:
            (odometry if sorted(keys) == sorted([odometry_from, last]) else closures).append(f)
        else:
            base.add(f)
    if len(odometry) != 1 or not closures:
        print(f"gtsam_isam2: keyframe {last}: {len(odometry)} odometry and {len(closures)} other edges", file=sys.stderr)
        return 1
    keys = sorted(initial.keys())
    anchor = keys[0]
    if is3d:
        prior = gtsam.PriorFactorPose3(anchor, initial.atPose3(anchor), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
    else:
        prior = gtsam.PriorFactorPose2(anchor, initial.atPose2(anchor), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
    base.add(prior)
    base_values = gtsam.Values()
    for k in keys:
        if k == last:
            continue
        if is3d:
            base_values.insert(k, initial.atPose3(k))
        else:
            base_values.insert(k, initial.atPose2(k))
    new_value = gtsam.Values()
    if is3d:
        new_value.insert(last, initial.atPose3(last))
    else:
        new_value.insert(last, initial.atPose2(last))

    def measure(edges, relinearize):
        updates, marginals = [], []
        for _ in range(repeats):
            params = gtsam.ISAM2Params()
            params.enableRelinearization = relinearize
            isam = gtsam.ISAM2(params)
            isam.update(base, base_values)
            if relinearize:
                for _ in range(10):
                    isam.update()
            added = gtsam.NonlinearFactorGraph()
            for f in edges:
                added.add(f)
            t0 = time.perf_counter()
            isam.update(added, new_value)
            t1 = time.perf_counter()
            cov = isam.marginalCovariance(last)
            t2 = time.perf_counter()
            assert np.all(np.isfinite(cov))
            updates.append(t1 - t0)
            marginals.append(t2 - t1)
        return statistics.median(updates), statistics.median(marginals)

    try:
        from importlib.metadata import version as dist_version
        version = dist_version("gtsam")
    except Exception:
        version = "unknown"
    print(f"gtsam_version {version}")
    print(f"pinned_cpu {cpu if cpu is not None else 'none'}")
    print(f"repeats {repeats}")
    print(f"base_factors {base.size()}")
    for prefix, relinearize in (("", False), ("relinearizing_", True)):
        ou, om = measure(odometry, relinearize)
        cu, cm = measure(odometry + closures, relinearize)
        print(f"{prefix}odometry_update_seconds {ou:.9f}")
        print(f"{prefix}odometry_marginal_seconds {om:.9f}")
        print(f"{prefix}closure_update_seconds {cu:.9f}")
        print(f"{prefix}closure_marginal_seconds {cm:.9f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
