#!/usr/bin/env bash
# The test command: unit tests of every crate and the end-to-end tests that
# start real cells (lockstep, one domain each, one cell at a time).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo build --release --bins
# A cell that scripts/up.sh left running (the README's first command leaves
# one) would hold a CPU with its SCHED_FIFO loops, and the tests' own
# realtime cells need it: two spinning cells on two cores starve each other.
for dir in run/*/; do
    domain="$(basename "$dir")"
    [ -n "$(scripts/cell-pids.sh "$dir")" ] || continue
    again="scripts/up.sh"
    [ "$domain" = cell ] || again="CELL_DOMAIN=$domain $again"
    echo "test.sh: stopping the cell '$domain' that scripts/up.sh started: the tests need both CPUs ($again starts it again)" >&2
    CELL_DOMAIN="$domain" scripts/down.sh --quiet
done
# The end-to-end tests run these binaries as built here, without building
# them again under the test build's features.
export CELL_BIN_DIR="${CELL_BIN_DIR:-$PWD/target/release}"
# The Python client of docs/clients.md runs in a virtual environment of its own.
if [ -z "${CELL_PYTHON:-}" ]; then
    if py="$(scripts/pyenv.sh)"; then
        export CELL_PYTHON="$py"
    else
        echo "test.sh: no Python virtual environment (python3 -m venv and pip install iceoryx2); the Python client test will fail" >&2
    fi
fi
cargo test --workspace --release "$@"
