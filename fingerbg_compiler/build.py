"""Stage 6: C source -> loaded shared library.

Each model becomes a plain C shared library (no Python in it), compiled by the C compiler and
linked to the runtime library: csrc/fbg_runtime.c and csrc/fbg_api.c, built once per SUNDIALS
installation (and runtime source and flags), not once per model.  The model library finds the
runtime beside it ($ORIGIN) when it is copied out (`fingerbg compile -o DIR`); in the cache the
runtime is loaded first, from its own entry, and the model's need of it (by its soname, which
carries the runtime's key) is met by that.  Python loads both with cffi in ABI mode (ffi.dlopen).

Both kinds of library are cached in folders keyed by a hash of everything that affects the
binary (generated code, runtime source, flags, SUNDIALS version and prefix), so compiling the
same model again loads it without running the C compiler.

The cache heals itself: each entry records its library's size and sha256 when it is written
(`library.json`), and a library is loaded only after both are checked, since loading a damaged
file can crash the process (a truncated mapped file gives SIGBUS).  An entry that fails the check
or the load is removed and built again, with a `CacheWarning` naming it and the cause.  A lock file
per entry keeps other processes out while one checks, removes or installs it.  The runtime's
entries (under `runtime/` in the cache) are kept by the same code as the models'.
"""
from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import cffi

from .codegen import CSource
from .errors import BuildError
from .resources import resource_dir

# Every model links CVODES, a superset of CVODE's API (the runtime calls only the common part): CVODE and
# CVODES export the same symbols, so one process can hold only one of them per library tree, and the
# sensitivity work needs CVODES.  It comes first, so that the model's symbols resolve in it even when
# the process already holds Debian's libsundials_nvecserial.so.6 & co. (scikits.odes, the reference,
# links those; the loader shares a library by its soname).  SUNDIALS 6.4 also bundles the serial
# vector and the dense, band and sparse matrices and solvers into libsundials_cvodes, 7 does not
# promise it: each module used is linked by name (Debian 12 ships them all with libsundials-dev).
SUNDIALS_LIBRARIES = ["sundials_cvodes", "sundials_nvecserial", "sundials_sunmatrixdense", "sundials_sunlinsoldense",
                      "sundials_sunmatrixband", "sundials_sunlinsolband",
                      "sundials_sunmatrixsparse", "sundials_sunlinsolklu", "klu"]
# The optimised SUNDIALS that scripts/build_sundials.sh (run by scripts/setup.sh) builds from Debian's
# source package, in ${XDG_CACHE_HOME:-~/.cache}/fingerbg-sundials/sundials-<version>-release; complete
# once its stamp file exists.  Not under $FINGERBG_CACHE: the CI points that at a fresh folder.
OPTIMISED_SUNDIALS_VERSION = "6.4.1"
OPTIMISED_SUNDIALS_STAMP = ".fingerbg-stamp"
UNOPTIMISED_WARNING = ("fingerbg: using Debian's unoptimised SUNDIALS 6.4 (about 1.7-2x slower per step); "
                       "run scripts/setup.sh to build an optimised one")
SUITESPARSE_INCLUDE = ["/usr/include/suitesparse"]  # Debian's klu.h, included by sunlinsol_klu.h
# Appended after Python's own CFLAGS (e.g. "-g -O3"), so these win: -O2, no debug info.
COMPILE_FLAGS = ["-O2", "-g0", "-std=c99", "-fno-math-errno"]
# Generated C larger than this is built with -O1 instead: on the chains of bench/chain.py gcc
# then takes half the CPU time (0.25 MB: 1.4 s instead of 3.0 s; 1.1 MB: 4.9 s instead of 10.5 s)
# while the right-hand side, the Jacobian and whole simulations run as fast as with -O2
# (straight-line code; bench/results/compile_flags.md).
LARGE_SOURCE_BYTES = 200_000
# ... and without gcc's dead-store elimination (both passes), which finds nothing to remove in the
# generated code (straight-line constants; every store into v[] or an output is read later) but
# walks the aliases of every store: gcc's CPU time on a Jacobian unit of the chain N = 8 4.8 -> 3.9 s,
# the machine code identical (objdump of each unit compared; bench/results/compile_profile.md).
LARGE_SOURCE_EXTRA_FLAGS = ["-fno-dse", "-fno-tree-dse"]
# Generated C larger than this has its part functions (codegen.PART_SIZE steps each) compiled as
# separate translation units, one C compiler per core, before cffi builds the rest: gcc is about
# half of a large model's cold compile, and one translation unit keeps one core busy.
PARALLEL_SOURCE_BYTES = 400_000
_PART_FUNCTION = re.compile(r"^static int (model_\w+_part\d+)(\(double t, const double \*x, const double \*p, "
                            r"double \*v\))\n\{\n.*?^\}\n", re.DOTALL | re.MULTILINE)

MANIFEST = "library.json"  # in each cache entry: the library's file name, size and sha256
_CACHE_KEY = re.compile(r"[0-9a-f]{64}")

# The runtime library: its sources (compiled into it) and the headers they and the models include.
RUNTIME_SOURCES = ("fbg_runtime.c", "fbg_api.c", "fbg_inputs.c")
RUNTIME_PRIVATE_HEADERS = ("fbg_inputs.h",)  # used by the runtime's sources only
RUNTIME_HEADERS = ("fbg_runtime.h", "fbg_model_api.h")
# Of the flags Python's CFLAGS gave the cffi builds before, the ones that matter to the code, so that
# the libraries compute bit for bit what those did (no FMA contraction either way: -std=c99).
BASE_FLAGS = ["-fPIC", "-fwrapv", "-DNDEBUG"]
# The generated code reads M_PI & co. of <math.h>, which -std=c99 hides: Python.h used to define
# _GNU_SOURCE before it (cffi put the model in an extension module); the model library does so itself.
MODEL_FLAGS = ["-D_GNU_SOURCE"]
# How a model library is linked (besides the runtime): it finds the runtime beside itself when copied
# out; it has no soname, so that a program linked with -l<name> needs lib<name>.so by that name.
MODEL_LINK_FLAGS = ["-Wl,-rpath,$ORIGIN", "-Wl,--no-undefined", "-lm"]
RUNTIME_FOLDER = "runtime"  # the runtime's entries, under the cache root

_loaded: dict[str, "Library"] = {}  # key -> library, so one process loads each library once
_runtimes: dict[str, "Runtime"] = {}  # the same for the runtime libraries
_lock = threading.RLock()  # (a model's load loads its runtime under the same lock)


@dataclass(frozen=True)
class Runtime:
    """The loaded runtime library of one SUNDIALS installation and runtime source."""

    key: str
    path: Path
    from_cache: bool
    build_seconds: float
    lib: object = field(repr=False, compare=False)  # cffi's library object of ffi.dlopen


@dataclass(frozen=True)
class Library:
    """A loaded model library; `lib` calls it (cffi ABI mode), `runtime` is the runtime it links."""

    key: str
    path: Path
    from_cache: bool
    build_seconds: float
    lib: object = field(repr=False, compare=False)
    runtime: Runtime | None = field(default=None, repr=False, compare=False)

    @property
    def ffi(self):
        return api_ffi()

    def shape(self) -> "LibraryShape":
        """The sizes and the Jacobian pattern of the library's own model descriptor."""
        d, ffi = self.lib.fbgm_descriptor(), self.ffi
        colptr = ffi.unpack(d.jac_colptr, d.n_states + 1)
        cols = [c for c in range(d.n_states) for _ in range(colptr[c], colptr[c + 1])]
        return LibraryShape(d.n_states, d.n_params, d.n_outputs, d.n_modes,
                            tuple(ffi.unpack(d.jac_rowind, d.jac_nnz)), tuple(cols))

@dataclass(frozen=True)
class LibraryShape:
    """What the compiled model says about itself: the cached ModelInfo must agree with it."""

    n_states: int
    n_params: int
    n_outputs: int
    n_modes: int  # switching surfaces
    jacobian_rows: tuple  # the Jacobian's entries in the order the library writes them
    jacobian_cols: tuple


class CacheWarning(UserWarning):
    """A damaged cache entry was found and removed; what it held is built again."""


def is_cache_key(key) -> bool:
    """Whether `key` is a cache key (64 lowercase hex digits): nothing else may name a cache folder."""
    return isinstance(key, str) and _CACHE_KEY.fullmatch(key) is not None


def cache_root() -> Path:
    env = os.environ.get("FINGERBG_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fingerbg"


def optimised_sundials_prefix() -> Path:
    """Where scripts/build_sundials.sh installs the optimised SUNDIALS (whether or not it is there)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fingerbg-sundials" / f"sundials-{OPTIMISED_SUNDIALS_VERSION}-release"


def sundials_prefix() -> str:
    """The SUNDIALS installation models build against: $SUNDIALS_DIR if set (e.g. a SUNDIALS 7 build),
    else the optimised build of scripts/setup.sh when it is complete, else "" (the system's, Debian's)."""
    prefix = os.environ.get("SUNDIALS_DIR")
    if prefix:
        return prefix
    optimised = optimised_sundials_prefix()
    if (optimised / OPTIMISED_SUNDIALS_STAMP).is_file():
        return str(optimised)
    return ""


def _sundials_dirs() -> tuple[list[str], list[str]]:
    """Include and library folders of sundials_prefix() (none for the system's)."""
    prefix = sundials_prefix()
    if not prefix:
        return [], []
    lib = [str(Path(prefix) / d) for d in ("lib", "lib64") if (Path(prefix) / d).is_dir()]
    return [str(Path(prefix) / "include")], lib


_warned_unoptimised = threading.Event()


def sundials_libraries() -> list[str]:
    """The libraries a model links, in link order; warns once per process when that is Debian's build."""
    if not sundials_prefix() and not _warned_unoptimised.is_set():
        _warned_unoptimised.set()
        print(UNOPTIMISED_WARNING, file=sys.stderr)
    libraries = list(SUNDIALS_LIBRARIES)
    if int(sundials_version().split(".")[0]) >= 7:
        libraries.insert(1, "sundials_core")  # SUNContext & co. moved there; the model calls them itself
    return libraries


def sundials_version() -> str:
    includes, _ = _sundials_dirs()
    for folder in includes + ["/usr/local/include", "/usr/include"]:
        config = Path(folder) / "sundials" / "sundials_config.h"
        if config.is_file():
            m = re.search(r'#define SUNDIALS_VERSION "([^"]+)"', config.read_text(errors="replace"))
            if m:
                return m.group(1)
    raise BuildError(
        "SUNDIALS headers not found: install them with 'apt-get install -y libsundials-dev' "
        "(or set SUNDIALS_DIR to a SUNDIALS installation prefix)"
    )


def sundials_identity() -> str:
    """Which SUNDIALS models build against now (prefix and version), for keys of cached models: a
    model compiled against Debian's SUNDIALS is compiled again once the optimised one is there."""
    try:
        return f"{sundials_prefix()}|{sundials_version()}"
    except BuildError:
        return sundials_prefix()  # no headers: compiling will say so


def runtime_cdef() -> str:
    """The runtime header as cffi declarations: types and integer constants, no preprocessor logic."""
    header = (resource_dir("csrc") / "fbg_runtime.h").read_text()
    lines = []
    for line in header.splitlines():
        if line.lstrip().startswith("#"):
            if re.match(r"\s*#define\s+[A-Z_][A-Z0-9_]*\s+-?\d+\b", line):
                lines.append(re.sub(r"/\*.*?\*/", "", line))
            continue
        lines.append(line)
    return "\n".join(lines)


def compile_flags(source: CSource) -> list[str]:
    """The C compiler flags for this model's library (see LARGE_SOURCE_BYTES)."""
    if len(source.code) > LARGE_SOURCE_BYTES:
        return ["-O1" if flag == "-O2" else flag for flag in COMPILE_FLAGS] + LARGE_SOURCE_EXTRA_FLAGS
    return list(COMPILE_FLAGS)


def _hash(parts: dict) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def runtime_key() -> str:
    """The key of the runtime library: its source and flags, and the SUNDIALS it links."""
    csrc = resource_dir("csrc")
    return _hash({
        "sources": {name: (csrc / name).read_text() for name in RUNTIME_SOURCES + RUNTIME_HEADERS
                    + RUNTIME_PRIVATE_HEADERS},
        "flags": BASE_FLAGS + COMPILE_FLAGS,
        "libraries": sundials_libraries(),
        "sundials": sundials_version(),
        "sundials_dir": sundials_prefix(),
    })


def _key(source: CSource, runtime: str) -> str:
    """The key of a model library: its code and flags, and the key of the runtime it links (the
    runtime's headers are part of that).  Python is not: the library does not depend on it."""
    return _hash({"code": source.code, "flags": _model_flags(source), "link": MODEL_LINK_FLAGS, "runtime": runtime})


def _model_flags(source: CSource) -> list[str]:
    return BASE_FLAGS + MODEL_FLAGS + compile_flags(source)


def runtime_file_name(key: str) -> str:
    """The runtime's file name and soname: with its key, so that a process never takes one
    runtime for another (the loader matches a library's needs by soname)."""
    return f"libfbgrt-{key[:16]}.so"


def model_file_name(key: str) -> str:
    return f"libfbgm-{key[:24]}.so"


@functools.lru_cache(maxsize=1)
def api_ffi() -> cffi.FFI:
    """One FFI for every model library and runtime: the runtime header and the model entry points
    (the same declarations for all models)."""
    ffi = cffi.FFI()
    ffi.cdef(runtime_cdef() + "\n" + (resource_dir("templates") / "cdef.h.j2").read_text())
    return ffi


def _compiler() -> list[str]:
    return (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()  # as setuptools picked it


def _run_compiler(cmd: list[str], what: str) -> None:
    """Run the C compiler; a failure is a BuildError with the end of its output."""
    try:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, check=False)
    except OSError as exc:
        raise BuildError(f"the C compiler failed on {what}: cannot run {cmd[0]!r} ({exc})") from None
    if proc.returncode != 0:
        tail = "\n".join(proc.stdout.decode(errors="replace").strip().splitlines()[-30:])
        raise BuildError(f"the C compiler failed on {what} (exit status {proc.returncode})\n{tail}")


def _compile_runtime(key: str, work: Path) -> Path:
    """Build the runtime library (csrc/fbg_runtime.c and fbg_api.c, linked to SUNDIALS) in `work`."""
    csrc = resource_dir("csrc")
    includes, libdirs = _sundials_dirs()
    include_dirs = [str(csrc)] + includes + [d for d in SUITESPARSE_INCLUDE if Path(d).is_dir()]
    built = work / runtime_file_name(key)
    cmd = (_compiler() + ["-shared"] + BASE_FLAGS + COMPILE_FLAGS + [f"-I{d}" for d in include_dirs]
           + [str(csrc / name) for name in RUNTIME_SOURCES] + ["-o", str(built), f"-Wl,-soname,{built.name}"]
           + [f"-L{d}" for d in libdirs] + [f"-Wl,-rpath,{d}" for d in libdirs]
           + [f"-l{name}" for name in sundials_libraries()] + ["-lm"])
    _run_compiler(cmd, "the runtime library")
    return built


def _compile(source: CSource, name: str, runtime: Runtime, work: Path) -> Path:
    """Build the model library `name` in `work`: the generated code (large code in parallel
    translation units), linked to the runtime, which it finds beside itself when copied out."""
    csrc = resource_dir("csrc")
    flags = _model_flags(source)
    (work / "model.c").write_text(source.code)
    sources = [str(work / "model.c")]
    if len(source.code) > PARALLEL_SOURCE_BYTES:
        main, units = split_parts(source.code, os.cpu_count() or 1, main_alongside=True)
        if units:
            sources = _compile_units([main] + units, flags, [str(csrc)], work)
    built = work / name
    cmd = (_compiler() + ["-shared"] + flags + [f"-I{csrc}"] + sources
           + ["-o", str(built), f"-L{runtime.path.parent}", f"-l:{runtime.path.name}"] + MODEL_LINK_FLAGS)
    _run_compiler(cmd, "the generated model")
    return built


def export_library(library: Library, source: CSource, directory: Path, name: str) -> list[Path]:
    """Copy a model library out of the cache into `directory` as lib<name>.so, with the runtime it
    links (found there through its $ORIGIN run path) and the headers of its C API; the files written."""
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise ValueError(f"not a library name (a C identifier): {name!r}")
    directory.mkdir(parents=True, exist_ok=True)
    csrc = resource_dir("csrc")
    copies = {directory / f"lib{name}.so": library.path, directory / library.runtime.path.name: library.runtime.path}
    copies.update({directory / header: csrc / header for header in RUNTIME_HEADERS})
    for target, origin in copies.items():
        shutil.copyfile(origin, target)
    texts = {directory / f"{name}.h": source.header, directory / "model.c": source.code,
             directory / "model_cdef.h": source.cdef}
    for target, text in texts.items():
        target.write_text(text)
    return list(copies) + list(texts)


def _open_runtime(path: Path) -> object:
    """dlopen the runtime library at `path` (already checked against its record)."""
    try:
        lib = api_ffi().dlopen(str(path))
        lib.fbg_simulate  # noqa: B018 (looked up: a foreign library has no such symbol)
    except (OSError, AttributeError) as exc:
        raise BuildError(f"cannot load the runtime library {path}: {exc}") from None
    return lib


def _open_model(path: Path, root: Path) -> tuple[object, Runtime]:
    """dlopen the model library at `path` (already checked against its record) after the runtime its
    record names, which it links."""
    needed = json.loads((path.parent / MANIFEST).read_text()).get("runtime")
    if not is_cache_key(needed):
        raise BuildError(f"its record {MANIFEST} names no runtime library")
    runtime = _runtime(root, needed)
    try:
        lib = api_ffi().dlopen(str(path))
        lib.fbgm_descriptor  # noqa: B018
    except OSError as exc:
        raise BuildError(f"cannot load the model library {path}: {exc}") from None
    except AttributeError:
        raise BuildError(f"cannot load the model library {path}: it is not a fingerbg model library") from None
    return lib, runtime


def split_parts(code: str, units: int, main_alongside: bool = False) -> tuple[str, list[str]]:
    """The generated code with its part functions moved into `units` separate translation units
    (balanced by size), and those units.  Each unit starts with the code's preamble (its comment
    and includes); the main code keeps a declaration of each moved function.  The functions become
    external with hidden visibility, so the shared library exports nothing new.  With
    `main_alongside` the main code is compiled at the same time as the units (as a unit of its own):
    the first unit then gets that much less of the parts, so that each core has as much to do."""
    parts = list(_PART_FUNCTION.finditer(code))
    if units < 2 or len(parts) < 2:
        return code, []
    preamble = code[:parts[0].start()]
    bins: list[list[str]] = [[] for _ in range(min(units, len(parts)))]
    sizes = [0] * len(bins)
    if main_alongside:
        sizes[0] = len(code) - sum(m.end() - m.start() for m in parts)
    for m in sorted(parts, key=lambda m: -(m.end() - m.start())):
        i = sizes.index(min(sizes))
        bins[i].append('__attribute__((visibility("hidden"))) int' + m.group(0)[len("static int"):])
        sizes[i] += m.end() - m.start()
    main, last = [], 0
    for m in parts:
        main.append(code[last:m.start()])
        main.append(f'__attribute__((visibility("hidden"))) int {m.group(1)}{m.group(2)};\n')
        last = m.end()
    main.append(code[last:])
    return "".join(main), [preamble + "\n".join(b) for b in bins if b]


def _compile_units(units: list[str], flags: list[str], include_dirs: list[str], work: Path) -> list[str]:
    """Compile translation units to object files, all at once (one process each)."""
    cc = _compiler()
    procs = []
    for i, text in enumerate(units):
        c_file, o_file = work / f"model_part{i}.c", work / f"model_part{i}.o"
        c_file.write_text(text)
        cmd = cc + ["-c", "-fPIC"] + flags + [f"-I{d}" for d in include_dirs] + [str(c_file), "-o", str(o_file)]
        procs.append((o_file, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)))
    failed = []
    for o_file, proc in procs:
        output = proc.communicate()[0].decode(errors="replace")
        if proc.returncode != 0:
            failed.append(output)
    if failed:
        tail = "\n".join(failed[0].strip().splitlines()[-30:])
        raise BuildError(f"the C compiler failed on a part of the generated model\n{tail}")
    return [str(o) for o, _ in procs]


def _library_path(key: str, root: Path, name: str | None = None) -> Path:
    """Where the library of cache key `key` lives: root/ab/abcd.../`name` (by default the model
    library's name)."""
    if not is_cache_key(key):  # a key read from a file must not lead out of the cache
        raise ValueError(f"not a cache key (64 lowercase hex digits): {key!r}")
    return root / key[:2] / key / (name or model_file_name(key))


def _runtime_root(root: Path) -> Path:
    return root / RUNTIME_FOLDER


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_manifest(library: Path, **extra) -> None:
    """Record the library's name, size and sha256 (and `extra`, e.g. the runtime a model links)."""
    record = {"library": library.name, "size": library.stat().st_size, "sha256": _file_sha256(library), **extra}
    (library.parent / MANIFEST).write_text(json.dumps(record))


def _damage(target: Path) -> str | None:
    """Why the library `target` of an existing cache entry must not be loaded, or None when it is
    the file that was written: a regular file of the recorded size and sha256."""
    try:
        record = json.loads((target.parent / MANIFEST).read_text())
    except FileNotFoundError:
        return f"no size and hash are recorded for its library ({MANIFEST} is missing)"
    except (OSError, ValueError) as exc:
        return f"its record {MANIFEST} is unreadable ({exc})"
    if not (isinstance(record, dict) and record.get("library") == target.name
            and type(record.get("size")) is int and isinstance(record.get("sha256"), str)):
        return f"its record {MANIFEST} is malformed"
    try:
        status = target.lstat()
    except FileNotFoundError:
        return f"its library {target.name} is missing"
    if not stat.S_ISREG(status.st_mode):
        return f"its library {target.name} is not a regular file"
    if status.st_size != record["size"]:
        return f"its library is {status.st_size} bytes long, {record['size']} were written"
    if _file_sha256(target) != record["sha256"]:
        return "its library's sha256 differs from the one recorded when it was written"
    return None


def _load_entry(target: Path, open_library: Callable[[Path], object]) -> tuple[object | None, float, str | None]:
    """What `open_library` makes of the cached library at `target`, once checked, and the seconds
    that took; or None and why not (no cause: there is no entry).  The file is checked before it
    is loaded, never after."""
    if not target.parent.exists():
        return None, 0.0, None
    start = time.perf_counter()
    cause = _damage(target)
    if cause is None:
        try:
            return open_library(target), time.perf_counter() - start, None
        except BuildError as exc:
            cause = f"it failed to load: {exc}"
    return None, 0.0, cause


def _discard(folder: Path, cause: str) -> None:
    """Remove a damaged cache entry (renamed away first, so that the key is free at once) and say so."""
    warnings.warn(CacheWarning(f"damaged cache entry {folder}: {cause}; it was removed and is built again"),
                  stacklevel=4)
    trash = folder.parent / f"trash-{folder.name[:16]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        os.replace(folder, trash)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise BuildError(f"cannot remove the damaged cache entry {folder}: {exc}") from None
    if trash.is_dir() and not trash.is_symlink():
        shutil.rmtree(trash, ignore_errors=True)
    else:
        trash.unlink(missing_ok=True)


@contextmanager
def _entry_lock(root: Path, key: str):
    """Hold the lock file of one cache entry: other processes wait while this one checks, removes
    or installs the entry (a crashed holder releases it).  A cache that cannot be written has
    nothing to protect."""
    path = root / key[:2] / f"{key}.lock"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        yield
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _publish(target: Path, build: Callable[[Path], Path], extra_files: dict[str, str], record: dict) -> None:
    """Build a library with `build(work folder)` and publish its cache entry at once: the library
    as target.name, its record (with `record`), and `extra_files` (name -> text)."""
    root = target.parent.parent.parent
    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="build-", dir=root))
    try:
        built = build(work)
        staged = work / "staged"
        staged.mkdir()
        shutil.copy2(built, staged / target.name)
        _write_manifest(staged / target.name, **record)
        for name, text in extra_files.items():
            (staged / name).write_text(text)
        target.parent.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(staged, target.parent)  # atomic: a process that does not take the lock may have won
        except OSError:
            if _damage(target) is not None:
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _cached(root: Path, key: str, target: Path, open_library, build=None):
    """The library of an entry: checked and opened; a damaged entry is removed (CacheWarning) and,
    given `build` (work folder -> nothing: it publishes the entry), built again.  Returns (what
    `open_library` gave or None, whether it was built, seconds)."""
    start = time.perf_counter()
    with _entry_lock(root, key):
        opened, seconds, cause = _load_entry(target, open_library)
        if cause is not None:
            _discard(target.parent, cause)
        if opened is not None or build is None:
            return opened, False, seconds
        build()
        opened, _, cause = _load_entry(target, open_library)
        if opened is None:
            raise BuildError(f"the library just built in {target.parent} cannot be used: {cause}")
        return opened, True, time.perf_counter() - start


def _written(data: bytes, name: str) -> Callable[[Path], Path]:
    """A build step that writes a library's bytes (from a pickled model) instead of compiling it."""
    def write(work: Path) -> Path:
        (work / name).write_bytes(data)
        return work / name
    return write


def _runtime(root: Path, key: str | None = None, image: bytes | None = None) -> Runtime:
    """The runtime library of `key` (by default this compiler's), loaded once per process: from the
    cache under `root`; else installed there from `image` (its bytes), or built when it is this
    compiler's (a BuildError when it is not)."""
    with _lock:
        if key in _runtimes:
            return _runtimes[key]
        current = key is None
        key = key or runtime_key()
        if key in _runtimes:
            return _runtimes[key]
        rroot = _runtime_root(root)
        target = _library_path(key, rroot, runtime_file_name(key))

        def build():
            if image is not None:
                _publish(target, _written(image, target.name), {}, {})
            elif current or key == runtime_key():
                _publish(target, lambda work: _compile_runtime(key, work), {}, {})
            else:
                raise BuildError(f"the runtime library {key[:16]} is not in the cache, and this compiler builds "
                                 "another one")

        lib, built, seconds = _cached(rroot, key, target, _open_runtime, build)
        _runtimes[key] = Runtime(key, target, not built, seconds, lib)
        return _runtimes[key]


def runtime_library(cache_dir: Path | None = None) -> Runtime:
    """This compiler's runtime library: from the cache when a whole entry is there, else built."""
    return _runtime(Path(cache_dir) if cache_dir else cache_root())


def _library(key: str, root: Path, opened, built: bool, seconds: float) -> Library:
    lib, runtime = opened
    library = Library(key, _library_path(key, root), not built, seconds, lib, runtime)
    _loaded[key] = library
    return library


def load_cached_library(key: str, cache_dir: Path | None = None) -> Library | None:
    """The library of cache key `key` if it was built before and is whole (None otherwise; a
    damaged entry is removed, with a CacheWarning)."""
    root = Path(cache_dir) if cache_dir else cache_root()
    target = _library_path(key, root)
    with _lock:
        if key in _loaded:
            return replace(_loaded[key], from_cache=True, build_seconds=0.0)
        if not target.parent.exists():
            return None
        opened, _, seconds = _cached(root, key, target, lambda path: _open_model(path, root))
        return _library(key, root, opened, False, seconds) if opened is not None else None


def build_library(source: CSource, cache_dir: Path | None = None) -> Library:
    """The library of `source`: from the cache when a whole entry is there, else compiled and
    cached (a damaged entry is removed and built again, with a CacheWarning)."""
    root = Path(cache_dir) if cache_dir else cache_root()
    with _lock:
        runtime = runtime_library(root)
        key = _key(source, runtime.key)
        if key in _loaded:
            return replace(_loaded[key], from_cache=True, build_seconds=0.0)
        target = _library_path(key, root)
        files = {"model.c": source.code, "model.h": source.header}

        def build():
            _publish(target, lambda work: _compile(source, target.name, runtime, work), files, {"runtime": runtime.key})

        # Concurrent compiles of one model: the first builds, the others wait and load its library.
        opened, built, seconds = _cached(root, key, target, lambda path: _open_model(path, root), build)
        return _library(key, root, opened, built, seconds)


def library_image(library: Library) -> dict:
    """What a pickled model carries of its library: the keys and bytes of the model and runtime libraries."""
    return {"key": library.key, "model": library.path.read_bytes(),
            "runtime_key": library.runtime.key, "runtime": library.runtime.path.read_bytes()}


def install_library(image: dict, cache_dir: Path | None = None) -> Library:
    """The library of a `library_image`: from this process or the cache when it is there (whole),
    else installed into the cache from its bytes, runtime first, and loaded: no compiler runs."""
    root = Path(cache_dir) if cache_dir else cache_root()
    key, runtime_key_ = image["key"], image["runtime_key"]
    for k in (key, runtime_key_):
        if not is_cache_key(k):
            raise BuildError(f"not a cache key (64 lowercase hex digits): {k!r}")
    with _lock:
        library = load_cached_library(key, root)
        if library is not None:
            return library
        runtime = _runtime(root, runtime_key_, image["runtime"])
        target = _library_path(key, root)

        def build():
            _publish(target, _written(image["model"], target.name), {}, {"runtime": runtime.key})

        opened, built, seconds = _cached(root, key, target, lambda path: _open_model(path, root), build)
        return _library(key, root, opened, built, seconds)
