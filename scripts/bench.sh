#!/usr/bin/env bash
# Runs every benchmark of the cell, each figure side by side with its baseline
# in the same run, and prints the table (docs/performance.md explains it).
#
#   scripts/bench.sh [--seconds N]   everything: criterion benches, then all
#                                    figures with N s realtime windows (default 60);
#                                    about 10 minutes; the details behind the table
#                                    go to target/bench/bench-<UTC time>.json, and
#                                    the table in docs/performance.md is
#                                    regenerated from them (cell-bench table)
#   scripts/bench.sh --quick         short runs (under 60 s once built); prints ONE
#                                    JSON object with the ratios on stdout
#   --wait-quiet S                   first wait up to S s for the machine to be
#                                    under 25 % busy (default 300, --quick 0);
#                                    the figures wait up to 60 s more
#
# Builds the release binaries first and runs a private copy of them, so a
# rebuild by someone else during the run cannot mix versions. Benchmarks that
# run processes take the machine-wide cell lock of the end-to-end tests.
# Progress goes to stderr. Nothing here fails on a missed goal: it reports.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

quick=0
seconds=()
wait_quiet=""
while [ $# -gt 0 ]; do
    case "$1" in
        --quick) quick=1 ;;
        --seconds) seconds=(--seconds "${2:?--seconds needs a number}"); shift ;;
        --wait-quiet) wait_quiet="${2:?--wait-quiet needs a number}"; shift ;;
        -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "bench.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done

echo "bench.sh: building (release) ..." >&2
cargo build --release --quiet --bins >&2

snap="$(mktemp -d "${TMPDIR:-/tmp}/cell-bench-bin.XXXXXX")"
# Each long step runs in a process group of its own, which is stopped whole
# when this script is: a bench stopped by Ctrl-C or `timeout` must not leave
# its cells, loggers or the tunnel running on the machine. A cell's processes
# lead sessions of their own, out of the group's reach; their domains and
# config paths carry cell-bench's tag (its pid).
group=""
stop_group() {
    [ -n "$group" ] || return 0
    local tag="bench$((group % 100000))[a-z]"
    kill -TERM -- "-$group" 2>/dev/null || true
    pkill -TERM -f "$tag" 2>/dev/null || true
    sleep 2
    kill -KILL -- "-$group" 2>/dev/null || true
    pkill -KILL -f "$tag" 2>/dev/null || true
    rm -rf "${TMPDIR:-/tmp}"/cell-bench-*bench$((group % 100000))[a-z]*
}
trap 'stop_group; rm -rf "$snap"' EXIT
trap 'exit 143' TERM INT HUP
grouped() {
    setsid "$@" &
    group=$!
    local rc=0
    wait "$group" || rc=$?
    group=""
    return "$rc"
}
for b in cell-hal cell-controller cell-supervisor cellctl cell-logger cell-bridge logger-bench cell-bench; do
    cp "target/release/$b" "$snap/"
done
# The bridge's baseline: iceoryx2's own zenoh tunnel, built once into
# target/tools (about 15 minutes the first time; CELL_TUNNEL_BIN overrides).
tunnel="${CELL_TUNNEL_BIN:-$root/target/tools/bin/iox2-link-tunnel-zenoh}"
if [ ! -x "$tunnel" ] && [ "$quick" = 0 ]; then
    echo "bench.sh: installing the iceoryx2 zenoh tunnel (the bridge's baseline) into target/tools ..." >&2
    cargo install --quiet --locked iceoryx2-integrations-zenoh-link-tunnel-cli --version 0.10.0 \
        --root "$root/target/tools" >&2 || echo "bench.sh: the tunnel did not install; the bridge rows have no baseline" >&2
fi
export CELL_TUNNEL_BIN="$tunnel"
config="$root/config/cell.toml"

if [ "$quick" = 1 ]; then
    grouped "$snap/cell-bench" all --quick --json --config "$config" \
        --wait-quiet "${wait_quiet:-0}" "${seconds[@]}"
    exit 0
fi

lock="${TMPDIR:-/tmp}/microfactory-cell-tests.lock"
# Criterion writes under the workspace target whatever directory it runs in.
export CRITERION_HOME="$root/target/criterion"
benches=(-p cell-bench --bench cycle)
if [ -f services/supervisor/benches/trajectory.rs ]; then
    benches+=(-p cell-supervisor --bench trajectory)
fi
echo "bench.sh: building the criterion benches ..." >&2
cargo bench --quiet --no-run "${benches[@]}" >&2
"$snap/cell-bench" wait-quiet --seconds "${wait_quiet:-300}"
echo "bench.sh: criterion: Cycle::step (IJC, CC, empty) and trajectory generation" >&2
# The lock keeps a test cell from sharing the machine with the measurement.
grouped flock "$lock" cargo bench --quiet -p cell-bench --bench cycle >&2
if [ -f services/supervisor/benches/trajectory.rs ]; then
    grouped flock "$lock" cargo bench --quiet -p cell-supervisor --bench trajectory >&2
fi
details="$root/target/bench/bench-$(date -u +%Y%m%dT%H%M%SZ).json"
grouped "$snap/cell-bench" all --config "$config" --criterion "$root/target/criterion" \
    --wait-quiet "${wait_quiet:-60}" --save "$details" "${seconds[@]}"
ln -sf "$(basename "$details")" "$root/target/bench/latest.json"
echo "bench.sh: every run and distribution behind the table: $details (also target/bench/latest.json)" >&2

# The table in docs/performance.md comes from the details, never by hand:
# everything between its markers is replaced.
doc="$root/docs/performance.md"
if grep -q '^<!-- bench-table:begin -->$' "$doc" && grep -q '^<!-- bench-table:end -->$' "$doc"; then
    "$snap/cell-bench" table "$root/target/bench/latest.json" --markdown >"$snap/table.md"
    awk -v table="$snap/table.md" '
        /^<!-- bench-table:end -->$/ { skip = 0; print "" }
        !skip { print }
        /^<!-- bench-table:begin -->$/ {
            print ""
            while ((getline line < table) > 0) print line
            skip = 1
        }
    ' "$doc" >"$snap/performance.md"
    cp "$snap/performance.md" "$doc"
    echo "bench.sh: table regenerated in docs/performance.md" >&2
else
    echo "bench.sh: no bench-table markers in docs/performance.md; table not written" >&2
fi
