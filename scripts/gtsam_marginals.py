#!/usr/bin/env python3
"""GTSAM side of `cargo bench --bench marginals`.

Reads the linear system that the bench exported (the whitened factors of
`alc_core::covariance::Linearization`, zero right-hand side), builds a
`gtsam.GaussianFactorGraph` of `JacobianFactor`s from it, computes
`gtsam.Marginals` and, for every candidate `v`, the joint marginal
covariance of the robot's block `r` and `v`. From the blocks it forms the
relative covariance

    Σ_- = J Σ_rr Jᵀ + J Σ_rv + Σ_vr Jᵀ + Σ_vv

with the same `J` the bench used, and compares it with the bench's Σ_-:
per candidate ‖ΔΣ‖_max / ‖Σ‖_max, reported as the maximum over candidates.

Only the marginal computation is timed: `Marginals(graph, zero VectorValues)`
plus the joint marginals, not reading the file or building the graph. The
process is pinned to one CPU before GTSAM is imported, for a single-core
comparison with the bench (which runs faer with `Par::Seq`).

Usage: gtsam_marginals.py SYSTEM_FILE [--repeats N]

Output: `key value` lines on stdout (read by the bench):
    gtsam_version, pinned_cpu, repeats, build_seconds, marginals_seconds
    (the median run, by total time),
    marginals_seconds_min, construct_seconds and joint_seconds (of the
    median run), max_rel_diff, worst_candidate_variable, candidates.
Exit status 2 if gtsam cannot be imported (the message says why).

The file format (whitespace-separated tokens):
    alc-linear-system 1
    dim D
    variables B
    factors F
    F times:  m k  var_1 .. var_k  A_1 .. A_k   (each A_i m×D, row-major)
    robot R
    candidates C
    C times:  var  J (D×D, row-major)  Σ_- (D×D, row-major)
"""

import os
import sys
import time


def pin_to_one_cpu():
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "TBB_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[0]})
        return cpus[0]
    except (AttributeError, OSError):
        return None


def read_system(path):
    import numpy as np

    with open(path) as f:
        tok = f.read().split()
    pos = 0

    def take(n=1):
        nonlocal pos
        out = tok[pos:pos + n]
        pos += n
        return out

    def expect(word):
        got = take()[0]
        if got != word:
            raise ValueError(f"{path}: expected {word!r}, got {got!r}")

    expect("alc-linear-system")
    if take()[0] != "1":
        raise ValueError(f"{path}: unknown version")
    expect("dim")
    dim = int(take()[0])
    expect("variables")
    nvars = int(take()[0])
    expect("factors")
    nfactors = int(take()[0])
    factors = []
    for _ in range(nfactors):
        m, k = (int(x) for x in take(2))
        keys = [int(x) for x in take(k)]
        blocks = [np.array(take(m * dim), dtype=float).reshape(m, dim) for _ in range(k)]
        factors.append((m, keys, blocks))
    expect("robot")
    robot = int(take()[0])
    expect("candidates")
    ncand = int(take()[0])
    candidates = []
    for _ in range(ncand):
        var = int(take()[0])
        jac = np.array(take(dim * dim), dtype=float).reshape(dim, dim)
        sigma = np.array(take(dim * dim), dtype=float).reshape(dim, dim)
        candidates.append((var, jac, sigma))
    return dim, nvars, factors, robot, candidates


def main():
    args = sys.argv[1:]
    if not args:
        print(__doc__, file=sys.stderr)
        return 64
    path = args[0]
    repeats = 3
    if "--repeats" in args:
        repeats = max(1, int(args[args.index("--repeats") + 1]))
    cpu = pin_to_one_cpu()
    try:
        import numpy as np
        import gtsam
    except ImportError as e:
        print(f"cannot import gtsam/numpy with {sys.executable}: {e}", file=sys.stderr)
        return 2
    try:
        from importlib.metadata import version

        gtsam_version = version("gtsam")
    except Exception:  # noqa: BLE001 - informational only
        gtsam_version = getattr(gtsam, "__version__", "unknown")

    dim, nvars, factors, robot, candidates = read_system(path)

    t0 = time.perf_counter()
    graph = gtsam.GaussianFactorGraph()
    unit = {}
    for m, keys, blocks in factors:
        model = unit.setdefault(m, gtsam.noiseModel.Unit.Create(m))
        b = np.zeros(m)
        if len(keys) == 1:
            graph.add(gtsam.JacobianFactor(keys[0], blocks[0], b, model))
        elif len(keys) == 2:
            graph.add(gtsam.JacobianFactor(keys[0], blocks[0], keys[1], blocks[1], b, model))
        elif len(keys) == 3:
            graph.add(gtsam.JacobianFactor(keys[0], blocks[0], keys[1], blocks[1], keys[2], blocks[2], b, model))
        else:
            raise ValueError(f"factor with {len(keys)} blocks")
    zero = gtsam.VectorValues()
    for key in range(nvars):
        zero.insert(key, np.zeros(dim))
    build = time.perf_counter() - t0

    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        marginals = gtsam.Marginals(graph, zero)
        t1 = time.perf_counter()
        joints = []
        for var, _, _ in candidates:
            jm = marginals.jointMarginalCovariance([robot, var])
            joints.append((jm.at(robot, robot), jm.at(robot, var), jm.at(var, var)))
        t2 = time.perf_counter()
        runs.append((t2 - t0, t1 - t0, t2 - t1, joints))
        del marginals

    ordered = sorted(runs, key=lambda r: r[0])
    total, construct, joint, joints = ordered[len(ordered) // 2]

    worst = (0.0, None)
    for (var, jac, ours), (srr, srv, svv) in zip(candidates, joints):
        theirs = jac @ srr @ jac.T + jac @ srv + srv.T @ jac.T + svv
        theirs = 0.5 * (theirs + theirs.T)
        rel = np.abs(theirs - ours).max() / np.abs(theirs).max()
        if rel > worst[0] or worst[1] is None:
            worst = (rel, var)

    print(f"gtsam_version {gtsam_version}")
    print(f"pinned_cpu {cpu if cpu is not None else 'none'}")
    print(f"repeats {repeats}")
    print(f"build_seconds {build:.9f}")
    print(f"marginals_seconds {total:.9f}")
    print(f"marginals_seconds_min {ordered[0][0]:.9f}")
    print(f"construct_seconds {construct:.9f}")
    print(f"joint_seconds {joint:.9f}")
    print(f"max_rel_diff {worst[0]:.6e}")
    print(f"worst_candidate_variable {worst[1]}")
    print(f"candidates {len(candidates)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
