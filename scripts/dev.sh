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
    # The second Blender the extension is tested on: bpy 5.3.1 (native Gaussian splats) needs Python 3.13
    # and numpy 2, so it gets its own environment, as a real Blender has its own Python. usd-core stands in
    # for the pxr module the add-on's USD format imports (the bpy module has none; glTF needs only numpy). Without Python 3.13 the suite says so
    # and runs the 5.0.1 half (MACE_BLENDER53_PYTHON overrides the interpreter).
    b53=${MACE_BLENDER53_VENV:-$root/.venv-blender53}
    py313=""
    if command -v python3.13 >/dev/null && PYENV_VERSION=${PYENV_VERSION:-3.13.0} python3.13 -c 'import sys; sys.exit(sys.version_info[:2] != (3, 13))' 2>/dev/null; then
      py313="env PYENV_VERSION=${PYENV_VERSION:-3.13.0} python3.13"
    fi
    if [ -n "$py313" ] && [ ! -f "$b53/.mace-bpy-5.3.1" ]; then
      echo "dev.sh: setting up $b53 (bpy 5.3.1 on Python 3.13)" >&2
      ( [ -x "$b53/bin/python" ] || $py313 -m venv "$b53" ) \
        && "$b53/bin/python" -m pip install -q "bpy==5.3.1" "usd-core==26.11" >&2 \
        && touch "$b53/.mace-bpy-5.3.1" || echo "dev.sh: WARNING: could not set up bpy 5.3.1 in $b53" >&2
    fi
    [ -f "$b53/.mace-bpy-5.3.1" ] && export MACE_BLENDER53_PYTHON=${MACE_BLENDER53_PYTHON:-$b53/bin/python}
    cd "$root" && exec "$venv/bin/python" -m pytest "$@" ;;
  mace) exec "$venv/bin/mace" "$@" ;;
  python) exec "$venv/bin/python" "$@" ;;
  *) echo "usage: scripts/dev.sh demo [--quick] | test [pytest args] | mace ARGS | python ARGS" >&2; exit 2 ;;
esac
