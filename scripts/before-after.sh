#!/usr/bin/env bash
# Default jobs of two builds side by side, alternating in one run: a
# refactoring shows here that behaviour and speed did not change.
#
#   scripts/before-after.sh --before DIR [--after DIR] [--jobs N]
#
# DIR is a checkout whose target/release holds the binaries (build it first:
# git worktree add /tmp/before REV && cargo build --release --bins there).
# --after defaults to this checkout. Each round starts a cell of each build
# (its own up.sh and config, a domain of its own), runs N default jobs (IJC,
# then CC) in lockstep and then in realtime, and stops it. Prints one Markdown
# row per build, clock and law: the lockstep telemetry digests (equal digests:
# the same samples bit for bit), contour error, speed and missed commands.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
before=""
after="$root"
jobs=3
while [ $# -gt 0 ]; do
    case "$1" in
        --before) before="$(realpath "${2:?--before needs a checkout}")"; shift ;;
        --after) after="$(realpath "${2:?--after needs a checkout}")"; shift ;;
        --jobs) jobs="${2:?--jobs needs a number}"; shift ;;
        -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "before-after.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
    shift
done
[ -n "$before" ] || { echo "before-after.sh: --before DIR is needed (see --help)" >&2; exit 2; }
command -v jq >/dev/null || { echo "before-after.sh: needs jq" >&2; exit 1; }
for d in "$before" "$after"; do
    [ -x "$d/target/release/cellctl" ] || { echo "before-after.sh: no binaries in $d/target/release" >&2; exit 1; }
done
out="$(mktemp -d "${TMPDIR:-/tmp}/before-after.XXXXXX")"
current=""
cleanup() { [ -z "$current" ] || (cd "$current" && CELL_BIN_DIR="$current/target/release" scripts/down.sh >/dev/null 2>&1) || true; }
trap cleanup EXIT

# One build's jobs under one clock, appended to $out/<name>.jsonl.
jobs_of() {
    local name="$1" dir="$2" clock="$3"
    current="$dir"
    export CELL_BIN_DIR="$dir/target/release" CELL_DOMAIN="ba$$${name}"
    (cd "$dir" && scripts/up.sh "--$clock" >"$out/up-$name.log" 2>&1) || { cat "$out/up-$name.log" >&2; exit 1; }
    for _ in $(seq 1 "$jobs"); do
        for law in ijc cc; do
            "$CELL_BIN_DIR/cellctl" run --controller "$law" --wait --json |
                jq -c --arg b "$name" --arg c "$clock" '{build: $b, clock: $c} + .' >>"$out/jobs.jsonl"
        done
    done
    (cd "$dir" && scripts/down.sh >/dev/null 2>&1) || true
    current=""
}

for clock in lockstep realtime; do
    jobs_of before "$before" "$clock"
    jobs_of after "$after" "$clock"
done

echo "| build | clock | law | jobs | telemetry digests | mean contour error [um] | max [um] | speed_x | missed commands |"
echo "|---|---|---|---|---|---|---|---|---|"
jq -s -r '
  group_by([.clock, .controller, (.build == "after")]) | .[] |
  [.[0].build, .[0].clock, .[0].controller, (length | tostring),
   (map(.telemetry_digest // "-") | unique | join(" ")),
   (map(.mean_contour_error_m * 1e6) | "\(min * 1000 | round / 1000) to \(max * 1000 | round / 1000)"),
   (map(.max_contour_error_m * 1e6) | "\(min * 1000 | round / 1000) to \(max * 1000 | round / 1000)"),
   (map(.speed_x) | "\(min * 100 | round / 100) to \(max * 100 | round / 100)"),
   (map(.missed_commands // 0) | add | tostring)] |
  "| " + join(" | ") + " |"' "$out/jobs.jsonl"
echo
echo "job summaries in $out/jobs.jsonl"
