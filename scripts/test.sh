#!/usr/bin/env bash
# The test command of README.md: the Rust test suite, then the devkit parity checks.
# Installs what it needs itself: a Python venv with the official nuScenes devkit (the oracle)
# at .venv-devkit (about 0.6 GB, ~35 s the first time). Set BEVCON_SKIP_DEVKIT=1 to run the
# Rust tests only.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo test (workspace)"
cargo test --workspace --no-fail-fast

if [ "${BEVCON_SKIP_DEVKIT:-0}" = "1" ]; then
  echo "== devkit checks skipped (BEVCON_SKIP_DEVKIT=1)"
  exit 0
fi

PY=.venv-devkit/bin/python
if ! "$PY" -c "import nuscenes" 2>/dev/null; then
  echo "== installing nuscenes-devkit into .venv-devkit"
  python3 -m venv .venv-devkit
  .venv-devkit/bin/pip install -q --disable-pip-version-check nuscenes-devkit "opencv-python-headless<4.12"
fi

# The test build already compiled the binary (dev profile: dependencies at opt-level 3); reuse
# it rather than compiling everything again in release.
echo "== building bevcon for the devkit checks"
cargo build -p bevcon-cli
BEVCON=target/debug/bevcon
# The family features (issues 21, 23, 24): the binary with BEVFormer alone, BEVDet alone and
# Sparse4D alone (only bevcon-cli itself recompiles), and with no family at all (the registry's
# unbuilt paths; a check, no codegen).
echo "== building bevcon with each family feature set"
cargo build -p bevcon-cli --no-default-features --features bevformer
cargo build -p bevcon-cli --no-default-features --features bevdet
cargo build -p bevcon-cli --no-default-features --features sparse4d
cargo check -p bevcon-cli --no-default-features

status=0
run() {
  echo "== $*"
  if ! "$@"; then status=1; echo "FAILED: $*"; fi
}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

# The reader against the devkit on a hand-made dataset (velocities, projections, 2D boxes).
# (`cargo test` built the example with the workspace's features; `cargo run -p` would rebuild
# dependencies with other features.)
run "$PY" scripts/reader_devkit_check.py --bevcon "$BEVCON" --write-tiny target/debug/examples/write_tiny

# The synthetic world: the devkit loads it, agrees on velocities, projections, 2D boxes and
# lidar counts, and evaluates ground-truth predictions to AP 1 on every present class.
run "$BEVCON" data synth --out "$TMP/synth" --scenes 2 --samples-per-scene 5 --image-size 320x180 --seed 7 --quiet --no-stats
run "$BEVCON" data check --dataroot "$TMP/synth" --version v1.0-synth --decode
run "$BEVCON" data dump-annotations --dataroot "$TMP/synth" --version v1.0-synth --out "$TMP/synth-dump.json"
run "$PY" scripts/synth_devkit_check.py --python "$PY" --dataroot "$TMP/synth" --version v1.0-synth --dump "$TMP/synth-dump.json" --eval

# The evaluation against the devkit on every edge case.
run "$PY" scripts/eval_parity.py --python-devkit "$PY" --bevcon "$BEVCON"
exit $status
