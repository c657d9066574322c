#!/usr/bin/env bash
# N idle lockstep cells on this host, each with its cell-bridge, the bridges
# in one zenoh network (a star on the first cell's socket), as a fleet of
# cells is: the machine's CPU over 30 s, and `cellctl fleet` timed five
# times from the first bridge.
#
#   scripts/idle-fleet.sh [N]      (default 16)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
n="${1:-16}"
case "$n" in ''|*[!0-9]*) echo "idle-fleet.sh: N must be a number of cells, not '$n'" >&2; exit 2 ;; esac
bin="${CELL_BIN_DIR:-$root/target/release}"
export CELL_BIN_DIR="$bin"
[ -x "$bin/cellctl" ] || { echo "idle-fleet.sh: no binaries in $bin (cargo build --release first)" >&2; exit 1; }
cfg="$(mktemp -d)"
prefix="fleet$$x"
cleanup() {
    for (( i = 0; i < n; i++ )); do CELL_DOMAIN="$prefix$i" scripts/down.sh --quiet >/dev/null 2>&1 || true; done
    # The cells' logs go with them: each run would leave N directories in run/.
    rm -rf "$cfg" "$root/run/$prefix"*
}
trap cleanup EXIT
hub="unixsock-stream/${CELL_SOCKET_DIR:-/tmp/cell-$(id -u)}/${prefix}0.bridge.sock"
for (( i = 0; i < n; i++ )); do
    if [ "$i" = 0 ]; then c='connect = []'; else c="connect = [\"$hub\"]"; fi
    sed "s|^connect = \[\].*|$c|" config/cell.toml >"$cfg/cell$i.toml"
    CELL_DOMAIN="$prefix$i" scripts/up.sh --lockstep --bridge --config "$cfg/cell$i.toml" >"$cfg/up$i.log" 2>&1 \
        || { echo "idle-fleet.sh: cell $i did not come up:" >&2; tail -3 "$cfg/up$i.log" >&2; exit 1; }
done
sleep 10
# busy and total jiffies of all CPUs
cpu() { awk '/^cpu /{print $2+$3+$4+$7+$8, $2+$3+$4+$5+$6+$7+$8+$9}' /proc/stat; }
read -r b0 t0 < <(cpu); sleep 30; read -r b1 t1 < <(cpu)
cpus=$(nproc)
echo "$n idle cells with bridges: $(awk -v a="$b0" -v b="$b1" -v c="$t0" -v d="$t1" -v k="$cpus" 'BEGIN { printf "%.1f", 100 * k * (b - a) / (d - c) }') % of one core over 30 s, the whole machine"
for k in 1 2 3 4 5; do
    a=${EPOCHREALTIME/[.,]/}
    listed=$("$bin/cellctl" --remote "$hub" fleet | grep -c "^$prefix" || true)
    b=${EPOCHREALTIME/[.,]/}
    echo "cellctl fleet: $(( (b - a) / 1000 )) ms, $listed of $n cells listed"
done
