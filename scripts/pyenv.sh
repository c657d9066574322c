#!/usr/bin/env bash
# Makes target/py, a Python virtual environment with the iceoryx2 package of
# the cell's iceoryx2 release (for docs/clients.md and its test), once, and
# prints its python's path.   scripts/pyenv.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/target/py"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import iceoryx2' 2>/dev/null; then
    python3 -m venv "$venv" >&2
    "$venv/bin/pip" install --quiet --disable-pip-version-check "iceoryx2==0.10.*" >&2
fi
echo "$venv/bin/python"
