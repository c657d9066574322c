#!/usr/bin/env bash
# The test command: unit tests of every crate and the end-to-end tests that
# start real cells (lockstep, one domain each, one cell at a time).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo build --release --bins
# The end-to-end tests run these binaries as built here, without building
# them again under the test build's features.
export CELL_BIN_DIR="${CELL_BIN_DIR:-$PWD/target/release}"
cargo test --workspace --release "$@"
