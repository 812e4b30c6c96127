#!/usr/bin/env bash
# MPAR developer entry point.  Creates .venv with the pinned stack when it is missing or stale,
# then runs one job:
#   ./dev.sh demo [args]   set up, then run the main job (run_projection.py) on the simulated rig
#   ./dev.sh test [args]   set up, then run the whole test suite (pytest; args go to pytest)
#   ./dev.sh setup         only set up
#   ./dev.sh py ...        run the venv's python
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
py="${MPAR_PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3

setup() {
  local stamp="$venv/.mpar-stamp" want
  want="$(cat "$here/requirements.txt" "$here/requirements-dev.txt" | sha256sum | cut -d' ' -f1)"
  if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then return 0; fi
  if ! "$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    echo "dev.sh: bpy 5.0.1 needs Python 3.11; '$py' is $("$py" --version 2>&1). Set MPAR_PYTHON." >&2
    exit 2
  fi
  echo "dev.sh: setting up $venv (pinned packages from requirements-dev.txt)" >&2
  [[ -x "$venv/bin/python" ]] || "$py" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$here/requirements-dev.txt"
  echo "$want" > "$stamp"
}

cmd="${1:-demo}"; shift || true
case "$cmd" in
  setup) setup ;;
  demo)  setup; cd "$here"; exec "$venv/bin/python" run_projection.py "$@" ;;
  test)  setup; cd "$here"; exec "$venv/bin/python" -m pytest "$@" ;;
  py)    setup; cd "$here"; exec "$venv/bin/python" "$@" ;;
  *) echo "dev.sh: unknown command '$cmd' (use demo, test, setup or py)" >&2; exit 2 ;;
esac
