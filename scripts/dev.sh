#!/usr/bin/env bash
# Set up (once, and again whenever pyproject.toml changes) and run. Safe to re-run.
#   scripts/dev.sh demo [--quick]   the main job on the embedded default data
#   scripts/dev.sh test [pytest args]
#   scripts/dev.sh mace ARGS...     any engine command
# MACE_VENV overrides the environment folder (default .venv); MACE_PYTHON the Python 3.11 to build it with.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
venv=${MACE_VENV:-$root/.venv}
py=${MACE_PYTHON:-}
if [ -z "$py" ]; then
  for cand in python3.11 python3; do
    if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      py=$cand; break
    fi
  done
fi
[ -n "$py" ] || { echo "dev.sh: needs Python 3.11 (bpy 5.0.1 is built for it); set MACE_PYTHON" >&2; exit 1; }

stamp="$venv/.mace-installed-$(cat "$root/pyproject.toml" | sha1sum | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  echo "dev.sh: setting up $venv (first run or pyproject.toml changed)" >&2
  [ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  # torch first and pinned, so nothing pulls a CUDA build.
  "$venv/bin/python" -m pip install -q "torch==2.13.0"
  "$venv/bin/python" -m pip install -q -e "$root[blender,test]"
  rm -f "$venv"/.mace-installed-*
  touch "$stamp"
fi

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  demo) exec "$venv/bin/mace" demo "$@" ;;
  test)
    # Khronos' glTF-Validator (npm) for the asset tests, pinned, into .tools/ (ignored by git).
    validator_version=2.0.0-dev.3.10
    if command -v npm >/dev/null && [ ! -f "$root/.tools/.gltf-validator-$validator_version" ]; then
      npm install --silent --no-audit --no-fund --prefix "$root/.tools" "gltf-validator@$validator_version" >&2 \
        && touch "$root/.tools/.gltf-validator-$validator_version"
    fi
    cd "$root" && exec "$venv/bin/python" -m pytest "$@" ;;
  mace) exec "$venv/bin/mace" "$@" ;;
  python) exec "$venv/bin/python" "$@" ;;
  *) echo "usage: scripts/dev.sh demo [--quick] | test [pytest args] | mace ARGS | python ARGS" >&2; exit 2 ;;
esac
