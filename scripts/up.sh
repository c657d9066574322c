#!/usr/bin/env bash
# Starts the cell: HAL, controller and supervisor in the background, their logs
# under run/<domain>/. Builds what is missing (release) first.
#
#   scripts/up.sh [--lockstep|--realtime] [--controller LAW] [--config FILE] [--bridge] [--run]
#
# --bridge  also starts cell-bridge: the cell on zenoh at the config's [bridge] listen endpoints.
# --run     also runs the default job and prints its summary (cellctl run --wait).
# CELL_DOMAIN (default "cell") isolates this cell's iceoryx2 resources.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

clock=()
controller=()
config="$root/config/cell.toml"
run_job=0
bridge=0
while [ $# -gt 0 ]; do
    case "$1" in
        --lockstep|--realtime) clock=("$1") ;;
        --controller) controller=(--controller "${2:?--controller needs a law (cellctl switch --help lists them)}"); shift ;;
        --config) config="$(realpath "${2:?--config needs a file}")"; shift ;;
        --run) run_job=1 ;;
        --bridge) bridge=1 ;;
        -h|--help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "up.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done
[ -f "$config" ] || { echo "up.sh: config file $config not found" >&2; exit 1; }

domain="${CELL_DOMAIN:-cell}"
export CELL_DOMAIN="$domain"
rundir="${CELL_RUN_DIR:-$root/run/$domain}"
bin="${CELL_BIN_DIR:-$root/target/release}"
mkdir -p "$rundir"

# Alive: the pid runs and is not a zombie waiting to be reaped.
alive() {
    local p
    [ -f "$rundir/$1.pid" ] || return 1
    p="$(cat "$rundir/$1.pid")"
    kill -0 "$p" 2>/dev/null && ! grep -q '^State:.*zombie' "/proc/$p/status" 2>/dev/null
}

start() {
    local name="$1"; shift
    nohup "$bin/$name" --config "$config" "$@" >"$rundir/${name#cell-}.log" 2>&1 &
    echo $! >"$rundir/${name#cell-}.pid"
}
# Started after the cell is up: it has nothing to relay before.
start_bridge() {
    [ "$bridge" = 1 ] || return 0
    if alive bridge; then echo "cell-bridge is already running (pid $(cat "$rundir/bridge.pid"))"; return 0; fi
    start cell-bridge
    for _ in $(seq 1 100); do
        grep -q '^cell-bridge: serving' "$rundir/bridge.log" 2>/dev/null && break
        if ! alive bridge; then
            echo "up.sh: cell-bridge exited; its log ($rundir/bridge.log) says:" >&2
            tail -n 20 "$rundir/bridge.log" >&2
            exit 1
        fi
        sleep 0.1
    done
    sed -n 's/^cell-bridge: //p' "$rundir/bridge.log" | head -1
}

if alive hal && alive controller && alive supervisor; then
    echo "cell '$domain' is already up (pids $(cat "$rundir"/*.pid | tr '\n' ' ')); scripts/down.sh stops it"
    start_bridge
    if [ "$run_job" = 1 ]; then exec "$bin/cellctl" run --wait; fi
    exit 0
fi
# Some processes alive: restart only the missing ones (after a crash). iceoryx2
# removes a dead node's stale resources when the new node is created.
partial=0
if alive hal || alive controller || alive supervisor; then partial=1; fi

if [ -z "${CELL_BIN_DIR:-}" ]; then
    echo "building the cell (release) ..."
    cargo build --release --quiet --bins
fi

# A fresh start clears whatever a crash left: stray processes, then resources.
if [ "$partial" = 0 ]; then "$root/scripts/down.sh" --quiet; fi

restarted=()
alive hal || { start cell-hal "${clock[@]}"; restarted+=(hal); }
alive controller || { start cell-controller "${controller[@]}"; restarted+=(controller); }
# A supervisor joining a running cell must not switch drives on by itself.
sup_args=()
[ "$partial" = 1 ] && sup_args=(--no-auto-enable)
alive supervisor || { start cell-supervisor "${sup_args[@]}"; restarted+=(supervisor); }

# Up means what it means for every private cell (cell_harness::is_up): all three
# alive, the supervisor answers and has heard from both loops, ticks advance, no
# fault, and the drives on (a restarted cell keeps its drives as they were).
tick() { "$bin/cellctl" status --json 2>/dev/null | sed -n 's/^  "tick": \([0-9]*\),*/\1/p' || true; }
for _ in $(seq 1 200); do
    for p in hal controller supervisor; do
        if ! alive "$p"; then
            echo "up.sh: cell-$p exited during start-up; its log ($rundir/$p.log) says:" >&2
            tail -n 20 "$rundir/$p.log" >&2
            [ "$partial" = 1 ] || "$root/scripts/down.sh" --quiet
            exit 1
        fi
    done
    t1="$(tick)"
    if [ -n "$t1" ] && [ "$t1" -gt 0 ]; then
        sleep 0.1
        t2="$(tick)"
        st="$("$bin/cellctl" status --json 2>/dev/null || true)"
        if [ "$partial" = 0 ] && grep -q '"state": "fault"' <<<"$st"; then
            "$bin/cellctl" status >&2 || true
            echo "up.sh: the cell came up in fault (above). \`cellctl latency\` says whether this machine's" >&2
            echo "realtime floor fits the watchdog; \`cellctl enable\` retries, scripts/up.sh --lockstep runs" >&2
            echo "the deterministic clock. The processes are left running for inspection." >&2
            exit 1
        fi
        # The supervisor has heard from both loops (a restarted one learns
        # the drives' state from the HAL's first status).
        if [ -n "$t2" ] && [ "$t2" -gt "$t1" ] && grep -q '"controller": true' <<<"$st" &&
           grep -q '"hal": true' <<<"$st" &&
           { [ "$partial" = 1 ] || grep -q '"drives_enabled": true' <<<"$st"; }; then
            break
        fi
    fi
    sleep 0.1
done
if ! "$bin/cellctl" status >/dev/null 2>&1; then
    echo "up.sh: the cell did not come up within 20 s; logs are in $rundir" >&2
    "$root/scripts/down.sh" --quiet
    exit 1
fi
if [ "$partial" = 1 ]; then
    # A restarted supervisor never switches the drives on by itself: say how
    # they are, from the status the wait above ended on (the one that showed
    # the supervisor had heard from the HAL; asking again could time out).
    if grep -q '"drives_enabled": true' <<<"${st:-}"; then
        echo "restarted: ${restarted[*]}; the drives are on, as they were"
    else
        echo "restarted: ${restarted[*]}; the drives are off until \`cellctl enable\`"
    fi
fi

"$bin/cellctl" status
start_bridge
cat <<EOT

cell '$domain' is up; logs in $rundir
next:  $bin/cellctl status          state, drives, loop timing
       $bin/cellctl run --wait      run the default spiral and print its summary
       scripts/down.sh              stop the cell
EOT
if [ "$run_job" = 1 ]; then
    echo
    exec "$bin/cellctl" run --wait
fi
