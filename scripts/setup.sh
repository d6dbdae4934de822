#!/usr/bin/env bash
# Create .venv and install drivebet with its dependencies. torch==2.13.0 first and
# explicitly: it is the CPU build on this machine's disk; any other spec makes pip pick a
# multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."

pip_quiet() {  # pip, minus this machine's harmless find-links warnings; keeps pip's exit status
  python -m pip "$@" 2>&1 | { grep -v "is ignored" || true; }
  return "${PIPESTATUS[0]}"
}

# System libraries the SUMO binaries (sumo, netconvert, duarouter) link against.
missing=()
for pkg in libx11-6 libxext6 libxrender1 libgl1 libxcb1 libexpat1 libatomic1 libbsd0; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing system libraries: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq "${missing[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
. .venv/bin/activate
if ! python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  pip_quiet install -q torch==2.13.0
fi
pip_quiet install -q -e ".[test,ray]"  # ray: the optional --backend ray, which the tests exercise
python -c "import torch, highway_env, sumo, libsumo, drivebet; print('drivebet installed; torch', torch.__version__)"
