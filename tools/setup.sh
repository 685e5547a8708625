#!/usr/bin/env bash
# robomill set-up: system libraries, then the virtual environment with the project and its
# test extras. Idempotent: a second run only checks and returns. Called by `make`.
#   tools/setup.sh VENV_DIR [--browser]
# --browser (make test) also needs Debian's chromium, which the browser tests drive
# through Playwright (never `playwright install`: it downloads a browser of its own).
set -euo pipefail
venv=${1:-.venv}
python=${PYTHON:-python3}
browser=0
for arg in "${@:2}"; do
  case "$arg" in
    --browser) browser=1 ;;
    *) echo "robomill set-up: unknown argument $arg (usage: tools/setup.sh VENV_DIR [--browser])" >&2; exit 2 ;;
  esac
done

# System libraries the Python wheels load at import time: "library-soname debian-package why".
system_libs=(
  "libusb-1.0.so.0 libusb-1.0-0 open3d"
)

have_lib() {
  if command -v ldconfig >/dev/null 2>&1; then
    ldconfig -p 2>/dev/null | grep -q "$1" && return 0
  fi
  for d in /lib /usr/lib /lib/x86_64-linux-gnu /usr/lib/x86_64-linux-gnu /lib/aarch64-linux-gnu \
           /usr/lib/aarch64-linux-gnu /usr/local/lib; do
    [ -e "$d/$1" ] && return 0
  done
  return 1
}

# Programs, with --browser: "command debian-package why".
system_cmds=()
if [ "$browser" = 1 ]; then
  system_cmds+=("chromium chromium the browser tests")
fi

have_cmd() {
  command -v "$1" >/dev/null 2>&1 || [ -x "/usr/lib/$1/$1" ]
}

missing=()
reasons=()
for entry in "${system_libs[@]}"; do
  read -r soname pkg why <<<"$entry"
  if ! have_lib "$soname"; then
    missing+=("$pkg")
    reasons+=("$pkg for $why")
  fi
done
for entry in ${system_cmds[@]+"${system_cmds[@]}"}; do
  read -r cmd pkg why <<<"$entry"
  if ! have_cmd "$cmd"; then
    missing+=("$pkg")
    reasons+=("$pkg for $why")
  fi
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "robomill set-up: installing system packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "robomill set-up: missing system packages: ${reasons[*]}." >&2
    echo "Install them, then run make again:" >&2
    echo "    sudo apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
fi

if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "robomill set-up: Python >= 3.11 is needed; '$python' is $("$python" --version 2>&1)." >&2
  echo "Run make with PYTHON=/path/to/python3.11 (or newer)." >&2
  exit 1
fi
if [ ! -x "$venv/bin/python" ]; then
  echo "robomill set-up: creating $venv"
  "$python" -m venv "$venv"
fi

stamp="$venv/.robomill-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "robomill set-up: installing robomill and its test extras into $venv"
  # The build backend goes into the venv (pyproject.toml's [build-system] requires) and
  # robomill is built without an isolated build environment: pip set one up for every
  # install, 8 of its 10 s for the editable build alone.
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip \
    'setuptools>=77' wheel
  # --no-compile, then compileall on every core: pip compiles one module at a time (35 of
  # the 80 s of this install). The byte code is compiled here rather than on first import
  # because with PYTHONDONTWRITEBYTECODE set (as on some CI machines) it never is, and
  # every robomill process (each command, each batch worker) then compiles the numerical
  # stack again (17 s against 6.8 s to import it, measured side by side). The wheels' own
  # test suites are left out (half the files, never imported); a file that does not
  # compile, as some wheels ship, only stays uncompiled.
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-compile \
    --no-build-isolation -e '.[test]'
  site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
  "$venv/bin/python" -m compileall -q -j 0 -x '/(tests?|_?examples?|benchmarks?)/' "$site" \
    cam compensation metrology robotprog web >/dev/null || true
  touch "$stamp"
fi
