#!/usr/bin/env bash
# One command: a separate Python 3.11 environment with navsim v1.1 and nuplan-devkit from
# their sources, for navsim_bridge/export.py (it cannot share cfjax's environment: navsim
# v1.1 needs numpy 1.23, cfjax numpy >= 2.4; the two exchange only npz files).
#
#   bash navsim_bridge/setup_env.sh [VENV] [NAVSIM_SRC] [NUPLAN_SRC]
#
# VENV        where to build it (default: navsim_bridge/.venv)
# NAVSIM_SRC  a git clone of autonomousvision/navsim (any branch; v1.1 is checked out
#             into a work tree beside the venv); default: cloned from GitHub
# NUPLAN_SRC  a git clone of motional/nuplan-devkit; default: cloned from GitHub
# PYTHON      the interpreter to build the venv from (default: python3.11)
# BRIDGE_VLM  1: also install the optional "vlm" extra (torch, CPU), which only
#             `export.py --vlm-cache` needs: the `# vlm:` lines of requirements.txt. Off a
#             local wheel index, set TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu.
#
# Writes VENV/bridge_sources.json with the commits checked out; export.py copies it into
# every manifest. Takes ~3-6 min of pip on 2 cores and ~1.5 GB.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${1:-$here/.venv}"
navsim_src="${2:-}"
nuplan_src="${3:-}"
python="${PYTHON:-python3.11}"
navsim_commit="3e8291bfa89ff247231e0227778840cd0a036896"   # branch v1.1
nuplan_commit="e9241677997dd86bfc0bcd44817ab04fe631405b"   # master; v1.2's files as used

src="$venv/src"
mkdir -p "$src"
checkout() {  # name origin commit package-dir: only the Python package is checked out
    local name="$1" origin="$2" commit="$3" package="$4"
    if [ ! -d "$src/$name/.git" ]; then
        git clone --quiet --no-checkout "$origin" "$src/$name"
    fi
    git -C "$src/$name" sparse-checkout set --no-cone "/$package/"
    git -C "$src/$name" -c advice.detachedHead=false checkout --quiet "$commit"
}
checkout navsim "${navsim_src:-https://github.com/autonomousvision/navsim.git}" \
    "$navsim_commit" navsim
checkout nuplan-devkit "${nuplan_src:-https://github.com/motional/nuplan-devkit.git}" \
    "$nuplan_commit" nuplan

"$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet -r "$here/requirements.txt"
if [ "${BRIDGE_VLM:-0}" = 1 ]; then
    mapfile -t vlm_pkgs < <(sed -n 's/^# vlm: *//p' "$here/requirements.txt")
    "$venv/bin/python" -m pip install --quiet ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} \
        "${vlm_pkgs[@]}"
    "$venv/bin/python" -c 'import torch; print("navsim bridge env: torch", torch.__version__)'
fi
# Source trees on the path (their own requirement pins would pull numpy / hydra versions
# that do not run on 3.11): a .pth file, no setup.py run.
site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
printf '%s\n%s\n' "$src/nuplan-devkit" "$src/navsim" > "$site/navsim_bridge_sources.pth"
cat > "$venv/bridge_sources.json" <<JSON
{"navsim": {"repo": "autonomousvision/navsim", "commit": "$(git -C "$src/navsim" rev-parse HEAD)"},
 "nuplan-devkit": {"repo": "motional/nuplan-devkit", "commit": "$(git -C "$src/nuplan-devkit" rev-parse HEAD)"}}
JSON
"$venv/bin/python" - <<'PY'
import numpy, navsim, nuplan
from navsim.common.dataclasses import Scene  # noqa: F401
from navsim.planning.metric_caching.metric_cache import MetricCache  # noqa: F401
print("navsim bridge env ok: numpy", numpy.__version__, "navsim", navsim.__path__[0])
PY
