#!/usr/bin/env bash
# One-time set-up on a fresh Debian 12 machine (idempotent; fast when all is there):
# system packages (SUNDIALS, a C compiler, Python headers), an optimised SUNDIALS built once from
# Debian's source package (scripts/build_sundials.sh: about 40 s on 2 cores, cached outside the work
# tree), then a virtual environment .venv with this project installed in editable mode with its test
# dependencies.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
[ -f /usr/include/cvode/cvode.h ] || need+=(libsundials-dev)
command -v gcc >/dev/null || need+=(gcc)
command -v make >/dev/null || need+=(make)
python3 -c 'import sysconfig, os, sys; sys.exit(0 if os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")) else 1)' \
    || need+=(python3-dev)
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${need[*]}"
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

# Models link this build by default (fingerbg_compiler/build.py); Debian's unoptimised package, which
# scikits.odes (the reference) links, stays the fallback: a failure here (it installs CMake, dpkg-dev
# and libsuitesparse-dev if missing, then fetches the source) only warns.
if ! bash scripts/build_sundials.sh 6.4.1 >/dev/null; then
    echo "setup: WARNING: could not build the optimised SUNDIALS; models use Debian's unoptimised" \
         "SUNDIALS 6.4 (about 1.7-2x slower per step)" >&2
fi

if [ ! -x .venv/bin/python ]; then
    # System site packages: reuse numpy/scipy/sympy where the machine already has them.
    python3 -m venv --system-site-packages .venv
fi
stamp=.venv/.fingerbg-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
    # scikits.odes 2.7.x builds against SUNDIALS 6.x (Debian 12's libsundials-dev 6.4).
    echo "setup: installing fingerbg_compiler and its dependencies into .venv"
    if ! SUNDIALS_INST=/usr .venv/bin/python -m pip install -e ".[dev]" > .venv/pip.log 2>&1; then
        cat .venv/pip.log
        exit 1
    fi
    touch "$stamp"
fi
