#!/usr/bin/env bash
# Build an optimised SUNDIALS (shared, CMake Release: -O3 -DNDEBUG) from Debian's own source package
# and install it into a cached prefix outside the work tree.  Called by scripts/setup.sh; also usable
# by hand to get SUNDIALS 7 for testing:
#
#     scripts/build_sundials.sh            # 6.4.1 from bookworm's sources (what setup.sh builds)
#     scripts/build_sundials.sh 7.1.1      # 7.1.1 from trixie's sources; use it with SUNDIALS_DIR=<prefix>
#
# Why: Debian 12's libsundials 6.4.1 is compiled without optimisation (debian/rules sets CMAKE_C_FLAGS,
# which drops dpkg's -O2), and models spend about half their time per step inside SUNDIALS.
#
# The prefix is ${XDG_CACHE_HOME:-~/.cache}/fingerbg-sundials/sundials-VERSION-release (printed on the
# last line).  It does not depend on FINGERBG_CACHE, which the CI points at a fresh folder on every run:
# the model cache is cheap to refill, SUNDIALS is not.  fingerbg_compiler/build.py looks in the same
# place.  The prefix is complete only when its stamp file (.fingerbg-stamp: version, source package
# and flags) exists; with a matching stamp the build is skipped.
#
# Only what the models need is built: CVODE, CVODES, KINSOL, the serial vector, the dense, band and
# sparse matrices and their solvers, and KLU (Debian's libsuitesparse-dev); no ARKODE/IDA, examples,
# tests, Fortran or static libraries.  The source is fetched with a private apt configuration (its own
# deb-src list and index in a temporary folder), so the machine's apt sources are left as they are.
set -euo pipefail

version="${1:-6.4.1}"
case "$version" in
    6.4.1) suite=bookworm ;;
    7.1.1) suite=trixie ;;
    *) echo "build_sundials: no Debian suite known for SUNDIALS $version (6.4.1: bookworm, 7.1.1: trixie)" >&2; exit 2 ;;
esac
prefix="${XDG_CACHE_HOME:-$HOME/.cache}/fingerbg-sundials/sundials-$version-release"
multiarch="$(gcc -print-multiarch 2>/dev/null || echo x86_64-linux-gnu)"
cmake_options=(
    -DCMAKE_BUILD_TYPE=Release -DCMAKE_INSTALL_LIBDIR=lib
    -DBUILD_SHARED_LIBS=ON -DBUILD_STATIC_LIBS=OFF
    -DBUILD_CVODE=ON -DBUILD_CVODES=ON -DBUILD_KINSOL=ON
    -DBUILD_ARKODE=OFF -DBUILD_IDA=OFF -DBUILD_IDAS=OFF
    -DSUNDIALS_INDEX_SIZE=64 -DSUNDIALS_PRECISION=double
    -DENABLE_KLU=ON -DKLU_INCLUDE_DIR=/usr/include/suitesparse -DKLU_LIBRARY_DIR="/usr/lib/$multiarch"
    -DBUILD_NVECTOR_MANYVECTOR=OFF -DBUILD_FORTRAN_MODULE_INTERFACE=OFF
    -DEXAMPLES_ENABLE_C=OFF -DEXAMPLES_ENABLE_CXX=OFF -DEXAMPLES_INSTALL=OFF
)
# Everything that changes the installed binaries; a prefix with another stamp is rebuilt.
stamp_text="sundials $version from Debian $suite source; gcc $(gcc -dumpfullversion 2>/dev/null || echo unknown); ${cmake_options[*]}"
stamp="$prefix/.fingerbg-stamp"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$stamp_text" ]; then
    echo "$prefix"
    exit 0
fi

need=()
command -v cmake >/dev/null || need+=(cmake)
command -v dpkg-source >/dev/null || need+=(dpkg-dev)
command -v xz >/dev/null || need+=(xz-utils)
[ -f /usr/include/suitesparse/klu.h ] || need+=(libsuitesparse-dev)
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
if [ ${#need[@]} -gt 0 ]; then
    echo "build_sundials: installing ${need[*]}" >&2
    $SUDO apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

mkdir -p "$(dirname "$prefix")"
exec 9>"$prefix.lock"
flock 9  # two set-ups at once: the second waits, then finds the stamp
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$stamp_text" ]; then
    echo "$prefix"
    exit 0
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/fingerbg-sundials.XXXXXX")"
trap 'rm -rf "$work"' EXIT
log="$work/build.log"
on_error() { echo "build_sundials: failed; the last lines of its log:" >&2; tail -n 20 "$log" >&2 || true; }
trap 'on_error' ERR

# A private apt state: only the deb-src entry of this suite, its index in $work.
mkdir -p "$work/apt/sources.list.d" "$work/apt/lists/partial" "$work/apt/cache/archives/partial" "$work/src"
cat > "$work/apt/sources.list.d/fingerbg-src.sources" <<EOF
Types: deb-src
URIs: http://deb.debian.org/debian
Suites: $suite
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
apt_options=(-o Dir::Etc::SourceList=/dev/null -o "Dir::Etc::SourceParts=$work/apt/sources.list.d"
             -o "Dir::State::Lists=$work/apt/lists" -o "Dir::Cache=$work/apt/cache" -o Debug::NoLocking=1
             -o APT::Sandbox::User=root)
echo "build_sundials: fetching Debian's source of SUNDIALS $version ($suite)" >&2
apt-get "${apt_options[@]}" update >>"$log" 2>&1
(cd "$work/src" && apt-get "${apt_options[@]}" source "sundials/$suite") >>"$log" 2>&1
source_dir="$(find "$work/src" -maxdepth 1 -type d -name "sundials-$version*" | head -n 1)"
if [ -z "$source_dir" ]; then
    echo "build_sundials: $suite's source package is not SUNDIALS $version ($(ls "$work/src" | tr '\n' ' '))" >>"$log"
    false
fi

echo "build_sundials: building SUNDIALS $version (Release) into $prefix" >&2
rm -rf "$prefix"
cmake -S "$source_dir" -B "$work/build" -DCMAKE_INSTALL_PREFIX="$prefix" "${cmake_options[@]}" >>"$log" 2>&1
cmake --build "$work/build" --parallel "$(nproc)" >>"$log" 2>&1
cmake --install "$work/build" >>"$log" 2>&1
echo "$stamp_text" > "$stamp"
echo "$prefix"
