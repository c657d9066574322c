#!/usr/bin/env bash
# Default realtime jobs in a row beside each load of `cellctl latency --load`,
# each load started in a session of its own as a program from another
# terminal is, with a logger recording the default channels throughout.
# Prints one Markdown row per load (the table in docs/performance.md,
# "Realtime on a busy machine") and keeps each job's JSON summary.
#
#   scripts/loaded-jobs.sh [--jobs N] [--loads LETTERS] [--config FILE] [--keep-recording] [--cgroup DIR]
#
# --jobs N        jobs per load (default 20)
# --keep-recording keep the logger's MCAP (about 850 MB a minute) in the run's directory
# --cgroup DIR    start the cell in this cgroup, as a systemd unit is started in its own
#                 (for example /sys/fs/cgroup/cpu/system.slice/cell.service)
# --loads LETTERS any of "-abcdef" ("-": no load; default "-abcde"):
#                 a one busy loop, b two, c one at nice 19,
#                 d a two-job release build of cell-shared, e an I/O and memory churner,
#                 f headless Chromium (or $CHROMIUM) drawing WebGL from cell-view's
#                   live channels (scripts/browser-view.html, every channel subscribed)
# A job keeps real time when its speed_x is at least 0.99 and its
# slipped_ticks at most 0.5 % of its samples. Steal is the hypervisor's share
# of all CPU time over the load's jobs (/proc/stat).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

jobs=20
loads="-abcde"
keep_recording=0
cgroup=""
config="$root/config/cell.toml"
while [ $# -gt 0 ]; do
    case "$1" in
        --jobs) jobs="${2:?--jobs needs a number}"; shift ;;
        --loads) loads="${2:?--loads needs letters}"; shift ;;
        --config) config="$(realpath "${2:?--config needs a file}")"; shift ;;
        --keep-recording) keep_recording=1 ;;
        --cgroup) cgroup="${2:?--cgroup needs a directory}"; shift ;;
        -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "loaded-jobs.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done
command -v jq >/dev/null || { echo "loaded-jobs.sh: needs jq" >&2; exit 1; }
chromium="${CHROMIUM:-$(command -v chromium || command -v chromium-browser || command -v google-chrome || true)}"
case "$loads" in *f*) [ -n "$chromium" ] || { echo "loaded-jobs.sh: load f needs chromium (or CHROMIUM=path)" >&2; exit 1; } ;; esac
view_port=$(( 20000 + $$ % 20000 ))

bin="${CELL_BIN_DIR:-$root/target/release}"
export CELL_BIN_DIR="$bin"
export CELL_DOMAIN="loaded$$"
out="$root/target/loaded-jobs/$(date -u +%Y%m%d-%H%M%S)"
mkdir -p "$out"
load_pids=()

stop_load() {
    local p
    for p in "${load_pids[@]}"; do kill -- "-$p" 2>/dev/null || kill "$p" 2>/dev/null || true; done
    load_pids=()
    # Chromium's helpers may leave its process group.
    pkill -f -- "--user-data-dir=$out/browser-profile" 2>/dev/null || true
}
cleanup() {
    stop_load
    scripts/down.sh >/dev/null 2>&1 || true
    rm -rf "$out/build-target" "$out/browser-profile"
}
trap cleanup EXIT

# A program of its own session, as if started from another terminal.
detached() {
    setsid "$@" >/dev/null 2>&1 </dev/null &
    load_pids+=($!)
}

start_load() {
    case "$1" in
        -) ;;
        a) detached "$bin/cellctl" latency-load spin 0 ;;
        b) detached "$bin/cellctl" latency-load spin 0; detached "$bin/cellctl" latency-load spin 0 ;;
        c) detached "$bin/cellctl" latency-load spin 19 ;;
        d) detached bash -c "while :; do rm -rf '$out/build-target'; CARGO_TARGET_DIR='$out/build-target' cargo build --release -j2 -p cell-shared; done" ;;
        e) detached "$bin/cellctl" latency-load churn 0 ;;
        f)
            detached "$bin/cell-view" --listen "127.0.0.1:$view_port"
            sleep 1
            # Its own session as well; the console (stderr) is what it reports.
            setsid "$chromium" --headless=new --no-sandbox --use-angle=swiftshader \
                --enable-unsafe-swiftshader --enable-logging=stderr --v=0 --window-size=1280,720 \
                --user-data-dir="$out/browser-profile" \
                "file://$root/scripts/browser-view.html#127.0.0.1:$view_port" \
                >/dev/null 2>"$out/browser.log" </dev/null &
            load_pids+=($!)
            sleep 5
            ;;
        *) echo "loaded-jobs.sh: unknown load '$1' (letters of -abcdef)" >&2; exit 2 ;;
    esac
}

# Runs `cellctl $1`, keeping the slowest answer per command in ms. Timed with
# bash's own clock: a `date` would be one more program to start under the load.
timed() {
    local a b
    a=${EPOCHREALTIME/[.,]/}
    "$bin/cellctl" "$1" >/dev/null 2>>"$out/errors-$l.log" || echo "cellctl $1 failed" >>"$out/errors-$l.log"
    b=${EPOCHREALTIME/[.,]/}
    b=$(( (b - a) / 1000 ))
    [ "$b" -gt "${slowest[$1]}" ] && slowest[$1]=$b
    return 0
}

# steal and total jiffies of all CPUs
cpu_times() { awk '/^cpu /{t=0; for(i=2;i<=NF;i++) t+=$i; print $9, t}' /proc/stat; }

[ -x "$bin/cellctl" ] || { echo "loaded-jobs.sh: no binaries in $bin (cargo build --release first)" >&2; exit 1; }
[ -z "$cgroup" ] || [ -w "$cgroup/cgroup.procs" ] || { echo "loaded-jobs.sh: cannot start a process in cgroup $cgroup" >&2; exit 1; }
( [ -z "$cgroup" ] || echo "$BASHPID" >"$cgroup/cgroup.procs"
  exec scripts/up.sh --realtime --config "$config" ) >"$out/up.log" 2>&1 || { cat "$out/up.log" >&2; exit 1; }
"$bin/cell-logger" --out "$out/recording.mcap" >"$out/logger.log" 2>&1 &
logger=$!

echo "| load | jobs completed | within 0.99x and 0.5 % slipped | speed_x | slipped ticks per job | missed commands, $jobs jobs | longest miss run | steal | slowest status, disable, enable, abort |"
echo "|---|---|---|---|---|---|---|---|---|"
for (( i = 0; i < ${#loads}; i++ )); do
    l="${loads:$i:1}"
    start_load "$l"
    sleep 2
    read -r s0 t0 < <(cpu_times)
    : >"$out/jobs-$l.jsonl"
    declare -A slowest=([status]=0 [disable]=0 [enable]=0 [abort]=0)
    for (( j = 0; j < jobs; j++ )); do
        "$bin/cellctl" run --wait --json >>"$out/jobs-$l.jsonl" 2>>"$out/errors-$l.log" || echo '{"failed":true}' >>"$out/jobs-$l.jsonl"
        for c in status disable enable; do timed "$c"; done
    done
    # One job more, aborted a second in: an operator stopping the robot.
    "$bin/cellctl" run >/dev/null 2>>"$out/errors-$l.log" && sleep 1 && timed abort
    sleep 0.5
    read -r s1 t1 < <(cpu_times)
    stop_load
    steal=$(awk -v a="$s0" -v b="$s1" -v c="$t0" -v d="$t1" 'BEGIN { printf "%.2f", 100 * (b - a) / (d - c) }')
    slow="${slowest[status]}, ${slowest[disable]}, ${slowest[enable]}, ${slowest[abort]} ms"
    jq -rs --arg load "$l" --arg steal "$steal" --arg slowest "$slow" '
        def range(f): (map(f) | min) as $lo | (map(f) | max) as $hi | "\($lo) to \($hi)";
        (map(select(.speed_x != null))) as $ok
        | ($ok | map(select(.speed_x >= 0.99 and .slipped_ticks * 200 <= .samples)) | length) as $kept
        | "| \($load) | \($ok | length) of \(length) | \($kept) | "
          + ($ok | range(.speed_x * 1000 | round / 1000)) + " | "
          + ($ok | range(.slipped_ticks)) + " | "
          + ($ok | map(.missed_commands) | add | tostring) + " | "
          + ($ok | map(.longest_miss_run_ticks) | max | tostring) + " | "
          + "\($steal) % | \($slowest) |"
    ' "$out/jobs-$l.jsonl"
done
kill -INT "$logger" 2>/dev/null || true
wait "$logger" 2>/dev/null || true
echo
echo "logger: $(grep -E '^cell/controller/telemetry' "$out/logger.log" | head -1)"
if [ -f "$out/browser.log" ]; then
    echo "browser: $(grep -o 'view: [0-9]* messages, [0-9]* bytes' "$out/browser.log" | tail -1 | sed 's/^view: //') received; $(grep -o 'view: [0-9]* frames' "$out/browser.log" | tail -1 | sed 's/^view: //') in its last 5 s"
fi
[ "$keep_recording" = 1 ] || rm -f "$out/recording.mcap"
echo "job summaries in $out"
