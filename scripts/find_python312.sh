# Sourced by install.sh and wheel_smoke.sh: prints a Python 3.12 (LeRobot needs it) found on PATH or under
# pyenv, or fails with what to install.
find_python312() {
  local py
  for py in python3.12 /usr/bin/python3.12 "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python; do
    if "$py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; then echo "$py"; return 0; fi
  done
  echo "error: Python 3.12 not found (LeRobot requires it). Install it, e.g. 'pyenv install 3.12' or your OS package python3.12, then rerun." >&2
  return 1
}
