#!/usr/bin/env bash
# One command for `cargo bench --bench marginals` with its GTSAM comparison:
# makes sure a Python with gtsam (PyPI wheel, GTSAM 4.3) and numpy is there —
# installing them into target/gtsam-venv if missing — then runs the bench.
# Extra arguments go to cargo bench.
#
#   scripts/bench-marginals.sh
#   ALC_BENCH_GRAPHS=sphere2500.g2o,/path/to/parking-garage.g2o scripts/bench-marginals.sh
#
# Environment: ALC_PYTHON (use this interpreter, install nothing),
# ALC_GTSAM_VENV (venv directory, default target/gtsam-venv),
# ALC_GTSAM_SPEC (pip requirement, default gtsam==4.3.0), and the bench's own
# ALC_BENCH_RUNS, ALC_GTSAM_REPEATS, ALC_BENCH_SKIP_GTSAM and ALC_BENCH_GRAPHS
# (a file in data/graphs/ or a path, comma-separated; default intel and
# sphere2500).
# If gtsam cannot be installed the bench still runs and says why it skipped
# the comparison.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

has_gtsam() { "$1" -c 'import gtsam, numpy' >/dev/null 2>&1; }

if [[ -z "${ALC_PYTHON:-}" ]]; then
  venv="${ALC_GTSAM_VENV:-target/gtsam-venv}"
  spec="${ALC_GTSAM_SPEC:-gtsam==4.3.0}"
  if ! has_gtsam "$venv/bin/python"; then
    echo "bench-marginals: installing $spec and numpy into $venv" >&2
    if [[ ! -x "$venv/bin/python" ]]; then
      python3 -m venv "$venv" || echo "bench-marginals: python3 -m venv failed" >&2
    fi
    if [[ -x "$venv/bin/python" ]]; then
      "$venv/bin/python" -m pip install --quiet "$spec" numpy \
        || echo "bench-marginals: pip install $spec failed" >&2
    fi
  fi
  if has_gtsam "$venv/bin/python"; then
    ALC_PYTHON="$(cd "$venv/bin" && pwd)/python"
  else
    echo "bench-marginals: no gtsam; the bench will run without the comparison" >&2
    ALC_PYTHON=python3
  fi
  export ALC_PYTHON
fi
echo "bench-marginals: GTSAM side runs with $ALC_PYTHON" >&2
exec cargo bench --bench marginals "$@"
