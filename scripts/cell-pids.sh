#!/usr/bin/env bash
# The live processes of a cell's run directory, one "name pid" a line, the
# name from its pid file (hal, controller, supervisor, ...). A pid file
# outlives its process and a reused pid is someone else's: only a running
# cell binary counts.   scripts/cell-pids.sh RUNDIR
set -uo pipefail
for f in "${1:?usage: scripts/cell-pids.sh RUNDIR}"/*.pid; do
    [ -f "$f" ] || continue
    p="$(cat "$f")"
    case "$(tr '\0' ' ' 2>/dev/null <"/proc/$p/cmdline")" in
        */cell-*) echo "$(basename "$f" .pid) $p" ;;
    esac
done
