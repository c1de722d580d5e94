# Shared by scripts/test and scripts/dry-run: pick the interpreter, make the venv, install.
# ROBCAL_PYTHON chooses the interpreter (default python3; any CPython the package declares, >= 3.11).
# A failed install stops the script with pip's own error (nothing is hidden).
python=${ROBCAL_PYTHON:-python3}
"$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null || {
  echo "$0: $python is not Python >= 3.11 (robcal requires-python >= 3.11); set ROBCAL_PYTHON" >&2
  exit 1
}

make_venv() {  # make_venv DIR
  if [ -x "$1/bin/python" ] && ! "$1/bin/python" -c 'import sys' 2>/dev/null; then
    rm -rf "$1"  # a venv whose interpreter is gone
  fi
  if [ -x "$1/bin/python" ]; then
    want=$("$python" -c 'import sys; print(sys.version_info[:2])')
    have=$("$1/bin/python" -c 'import sys; print(sys.version_info[:2])')
    [ "$want" = "$have" ] || rm -rf "$1"  # made with another Python: start again
  fi
  [ -x "$1/bin/python" ] || "$python" -m venv "$1"
}

pip_install() {  # pip_install VENV ARGS...: quiet; on failure print pip's output and stop
  local venv=$1 out rc
  shift
  out=$("$venv/bin/python" -m pip install -q "$@" 2>&1) && rc=0 || rc=$?
  out=$(printf '%s\n' "$out" | grep -v '^WARNING: Location' || true)
  if [ "$rc" -ne 0 ]; then
    printf '%s\n' "$out" >&2
    echo "$0: pip install $* failed (exit $rc) on $("$venv/bin/python" -V 2>&1)" >&2
    exit "$rc"
  fi
  [ -z "$out" ] || printf '%s\n' "$out" >&2
}
