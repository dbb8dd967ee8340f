#!/usr/bin/env bash
# Builds alc-server statically on the host, packages it FROM scratch with
# buildah, runs the image, checks its gRPC health, calls ComputeTarget, and
# stops it with SIGTERM, expecting a clean exit.
#
#   apt-get install buildah        # once (Debian)
#   docker/buildah-scratch.sh      # from anywhere; PORT=50061 by default
#
# Works offline: FROM scratch pulls nothing. The container runs with
# chroot isolation, which needs no cgroup controllers (crun refuses hybrid
# cgroup setups such as this build machine).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PORT="${PORT:-50061}"
IMAGE=localhost/alc-server:scratch

echo "== static build"
RUSTFLAGS="-C target-feature=+crt-static" \
  cargo build --release --locked --target x86_64-unknown-linux-gnu --bin alc-server
cargo build --release --locked --bin alc-server --example call
cp target/x86_64-unknown-linux-gnu/release/alc-server docker/alc-server
trap 'rm -f docker/alc-server' EXIT
if ! file docker/alc-server | grep -q 'static'; then
  echo "alc-server is dynamically linked; a FROM scratch image cannot run it" >&2
  exit 1
fi

echo "== image"
buildah bud --quiet -f docker/Dockerfile.scratch -t "$IMAGE" docker/
buildah images "$IMAGE"

echo "== run"
ctr=$(buildah from "$IMAGE")
trap 'rm -f docker/alc-server; buildah rm "$ctr" >/dev/null 2>&1 || true' EXIT
buildah run --isolation chroot --network host "$ctr" -- /alc-server --listen "127.0.0.1:$PORT" --grace-period 5 &
runner=$!
for _ in $(seq 1 100); do
  if target/release/alc-server --health-check --listen "127.0.0.1:$PORT" 2>/dev/null; then break; fi
  sleep 0.1
done
target/release/alc-server --health-check --listen "127.0.0.1:$PORT"
echo "health: SERVING"
target/release/examples/call "127.0.0.1:$PORT" examples/requests/compute_target.json

echo "== SIGTERM"
pkill -TERM -f "^/alc-server --listen 127.0.0.1:$PORT" 
if wait "$runner"; then
  echo "stopped cleanly"
else
  echo "the container exited with status $?" >&2
  exit 1
fi
