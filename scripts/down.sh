#!/usr/bin/env bash
# Stops every process of the cell (domain CELL_DOMAIN, default "cell") and
# removes the domain's iceoryx2 resources.   scripts/down.sh [--quiet]
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
domain="${CELL_DOMAIN:-cell}"
rundir="${CELL_RUN_DIR:-$root/run/$domain}"
quiet=0
[ "${1:-}" = "--quiet" ] && quiet=1
say() { [ "$quiet" = 1 ] || echo "$@"; }

# Processes: by pid file first, then any cell binary still running in this
# domain. The supervisor comes first, so it has its signal before the others
# go and does not report their exit as a fault.
pids=()
while read -r name p; do
    if [ "$name" = supervisor ]; then pids=("$p" "${pids[@]}"); else pids+=("$p"); fi
done < <("$root/scripts/cell-pids.sh" "$rundir")
rm -f "$rundir"/*.pid
for p in $(pgrep -f -x '.*/(cell-hal|cell-controller|cell-supervisor|cell-logger|cell-bridge|cell-view)( .*)?' 2>/dev/null); do
    if tr '\0' '\n' <"/proc/$p/environ" 2>/dev/null | grep -qx "CELL_DOMAIN=$domain" ||
       { [ "$domain" = cell ] && ! tr '\0' '\n' <"/proc/$p/environ" 2>/dev/null | grep -q '^CELL_DOMAIN='; }; then
        case " ${pids[*]} " in *" $p "*) ;; *) pids+=("$p") ;; esac
    fi
done
if [ ${#pids[@]} -gt 0 ]; then
    kill -TERM "${pids[@]}" 2>/dev/null
    for _ in $(seq 1 50); do
        alive=0
        for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
        [ "$alive" = 0 ] && break
        sleep 0.1
    done
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && kill -KILL "$p" 2>/dev/null; done
    say "stopped ${#pids[@]} process(es) of cell '$domain'"
fi

# iceoryx2 resources of the domain: shared memory and the files under this
# user's iceoryx2 root (cell_shared::ipc::root_dir and ::prefix).
uid="$(id -u)"
ipc_root="${CELL_IPC_ROOT:-/tmp/iceoryx2-$uid}"
removed=0
kept=0
while IFS= read -r f; do
    if rm -rf "$f" 2>/dev/null && [ ! -e "$f" ]; then
        removed=$((removed + 1))
        continue
    fi
    kept=$((kept + 1))
    owner="$(stat -c '%U (uid %u)' "$f" 2>/dev/null || echo unknown)"
    if [ "$(stat -c %u "$f" 2>/dev/null)" != "$uid" ]; then
        why="it belongs to $owner, and in $(dirname "$f") only its owner or root may remove it"
    else
        why="$(rm -rf "$f" 2>&1 | sed 's/^rm: //' | head -1)"
    fi
    # Always said, --quiet or not: it may concern the next start.
    echo "down.sh: could not remove $f: $why" >&2
done < <(find /dev/shm "$ipc_root" -depth -name "${domain}_${uid}_*" 2>/dev/null)
say "removed $removed iceoryx2 resource(s) of domain '$domain'"
if [ "$kept" -gt 0 ]; then
    echo "down.sh: $kept file(s) of domain '$domain' remain; the cell ignores another user's file unless it stands where the cell opens its own (a cell start then names it; CELL_DOMAIN=<other> avoids it)" >&2
fi
exit 0
