#!/usr/bin/env python3
"""Odometry drift of a 2D g2o pose graph, measured against its own poses.

For windows of D metres of odometry (D = 5, 10, 25, 50, 100), composes the
graph's odometry edges (i -> i+1) from every 5th vertex and compares the
result with the relative pose of the graph's own vertex estimates at the
window's ends. Prints the RMS heading error (and per sqrt(metre), the unit of
a random walk) and the RMS position error (and as a share of the path).

    python3 scripts/drift-from-g2o.py data/graphs/intel.g2o

On the Intel Research Lab graph this gives the `Drift::INTEL_LAB` constants
of crates/alc-sim/src/robot.rs.
"""
import math
import sys


def read(path):
    vertices, odometry = {}, {}
    with open(path) as f:
        for line in f:
            t = line.split()
            if not t:
                continue
            if t[0] == "VERTEX_SE2":
                vertices[int(t[1])] = tuple(map(float, t[2:5]))
            elif t[0] == "EDGE_SE2":
                a, b = int(t[1]), int(t[2])
                if b == a + 1:
                    odometry[a] = tuple(map(float, t[3:6]))
    return vertices, odometry


def compose(p, m):
    c, s = math.cos(p[2]), math.sin(p[2])
    return (p[0] + c * m[0] - s * m[1], p[1] + s * m[0] + c * m[1], p[2] + m[2])


def relative(p, q):
    dx, dy = q[0] - p[0], q[1] - p[1]
    c, s = math.cos(p[2]), math.sin(p[2])
    return (c * dx + s * dy, -s * dx + c * dy, math.atan2(math.sin(q[2] - p[2]), math.cos(q[2] - p[2])))


def main(path):
    vertices, odometry = read(path)
    n = len(vertices)
    for window in (5, 10, 25, 50, 100):
        errors = []
        for i in range(0, n - 1, 5):
            p, j, driven = (0.0, 0.0, 0.0), i, 0.0
            while j < n - 1 and j in odometry and driven < window:
                m = odometry[j]
                p = compose(p, m)
                driven += math.hypot(m[0], m[1])
                j += 1
            if driven < window:
                break
            r = relative(vertices[i], vertices[j])
            heading = math.atan2(math.sin(p[2] - r[2]), math.cos(p[2] - r[2]))
            errors.append((heading, math.hypot(p[0] - r[0], p[1] - r[1])))
        if not errors:
            continue
        rh = math.sqrt(sum(e[0] ** 2 for e in errors) / len(errors))
        rp = math.sqrt(sum(e[1] ** 2 for e in errors) / len(errors))
        print(
            f"{window:>4} m: {len(errors):>4} windows; heading {math.degrees(rh):.2f} deg RMS = "
            f"{rh / math.sqrt(window):.4f} rad/sqrt(m); position {rp:.3f} m RMS = {100 * rp / window:.2f} % of the path"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "data/graphs/intel.g2o")
