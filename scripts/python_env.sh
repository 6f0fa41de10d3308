# Sourced by install.sh, demo.sh and test.sh: picks the Python environment the project lives in and puts it
# first on PATH, so that `python`, `pip`, `fp-serve` and the other commands are the project's.
#
#   an active virtual environment ($VIRTUAL_ENV) or conda environment ($CONDA_PREFIX): used as it is;
#   otherwise the project's own .venv, created with `python3` (a Debian system Python included: its
#   PEP 668 "externally managed" install stays untouched; python3-venv is installed with apt if missing).
#
# After `use_python_env`, $FP_ENV_PYTHON is the interpreter and $FP_ENV_LINE says in one line which it is.

fp_root() { cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd; }

# Runs a command as root: directly when we are root, else through sudo.
as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"
  elif command -v sudo >/dev/null; then sudo "$@"
  else echo "error: '$*' needs root and there is no sudo; run it as root, then rerun this script" >&2; return 1
  fi
}

# Installs those of the Debian packages "$@" that are not installed yet (apt-get), saying which.
ensure_debs() {
  local p missing=()
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  [ "${#missing[@]}" -gt 0 ] || return 0
  echo "install: Debian packages ${missing[*]} (apt-get)"
  as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

use_python_env() {
  local root venv base
  root="$(fp_root)"
  if [ -n "${VIRTUAL_ENV:-}" ] && [ -x "$VIRTUAL_ENV/bin/python" ]; then
    venv="$VIRTUAL_ENV"; FP_ENV_LINE="the active virtual environment $venv"
  elif [ -n "${CONDA_PREFIX:-}" ] && [ -x "$CONDA_PREFIX/bin/python" ]; then
    venv="$CONDA_PREFIX"; FP_ENV_LINE="the active conda environment $venv"
  else
    venv="$root/.venv"
    if ! "$venv/bin/python" -c "import sys" 2>/dev/null; then
      base="$(command -v python3 || true)"
      [ -n "$base" ] || { echo "error: no python3 on PATH (Python 3.10 or newer is needed)" >&2; return 1; }
      "$base" -c "import sys; sys.exit(sys.version_info < (3, 10))" \
        || { echo "error: $base is Python $("$base" -V 2>&1); 3.10 or newer is needed" >&2; return 1; }
      if ! "$base" -c "import ensurepip, venv" 2>/dev/null; then
        echo "install: $base cannot create virtual environments without python3-venv"
        ensure_debs python3-venv
      fi
      echo "install: creating the project's virtual environment .venv with $base ($("$base" -V 2>&1))"
      rm -rf "$venv"
      "$base" -m venv "$venv"
    fi
    FP_ENV_LINE="the project's virtual environment .venv"
  fi
  [ -n "${CONDA_PREFIX:-}" ] && [ "$venv" = "$CONDA_PREFIX" ] || export VIRTUAL_ENV="$venv"
  export PATH="$venv/bin:$PATH"
  FP_ENV_PYTHON="$venv/bin/python"
  hash -r
}
