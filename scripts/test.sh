#!/usr/bin/env bash
# The test command: unit tests of every crate and the end-to-end tests that
# start real cells (lockstep, one domain each, one cell at a time).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo build --release --bins
cargo test --workspace --release "$@"
