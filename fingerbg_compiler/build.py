"""Stage 6: C source -> loaded shared library.

Each model becomes one CPython extension module built by cffi in API mode,
with the runtime `csrc/fbg_runtime.c` compiled in and SUNDIALS linked.  The
library is cached in a folder keyed by a hash of everything that affects the
binary (generated code, runtime, flags, cffi, Python ABI, SUNDIALS version),
so compiling the same model again loads it without running the C compiler.

The cache heals itself: each entry records its library's size and sha256 when it is written
(`library.json`), and a library is loaded only after both are checked, since loading a damaged
file can crash the process (a truncated mapped file gives SIGBUS).  An entry that fails the check
or the load is removed and built again, with a `CacheWarning` naming it and the cause.  A lock file
per entry keeps other processes out while one checks, removes or installs it.
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.util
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
# Generated C larger than this has its part functions (codegen.PART_SIZE steps each) compiled as
# separate translation units, one C compiler per core, before cffi builds the rest: gcc is about
# half of a large model's cold compile, and one translation unit keeps one core busy.
PARALLEL_SOURCE_BYTES = 400_000
_PART_FUNCTION = re.compile(r"^static int (model_\w+_part\d+)(\(double t, const double \*x, const double \*p, "
                            r"double \*v\))\n\{\n.*?^\}\n", re.DOTALL | re.MULTILINE)

MANIFEST = "library.json"  # in each cache entry: the library's file name, size and sha256
_CACHE_KEY = re.compile(r"[0-9a-f]{64}")

_loaded: dict[str, "Library"] = {}  # key -> library, so one process loads each library once
_lock = threading.Lock()


@dataclass(frozen=True)
class Library:
    key: str
    path: Path
    from_cache: bool
    build_seconds: float
    module: object = field(repr=False, compare=False)

    @property
    def ffi(self):
        return self.module.ffi

    @property
    def lib(self):
        return self.module.lib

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
        return ["-O1" if flag == "-O2" else flag for flag in COMPILE_FLAGS]
    return list(COMPILE_FLAGS)


def _key(source: CSource) -> str:
    csrc = resource_dir("csrc")
    parts = {
        "code": source.code,
        "cdef": source.cdef,
        "runtime": (csrc / "fbg_runtime.c").read_text(),
        "header": (csrc / "fbg_runtime.h").read_text(),
        "flags": compile_flags(source),
        "libraries": SUNDIALS_LIBRARIES,
        "sundials": sundials_version(),
        "sundials_dir": sundials_prefix(),
        "cffi": cffi.__version__,
        "python": sys.version,
        "abi": sysconfig.get_config_var("EXT_SUFFIX"),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


@contextmanager
def captured_output(path):
    """Send this process's stdout and stderr (file descriptors 1 and 2) to a file, for the compiler's chatter."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "wb") as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def _load(path: Path):
    """Import the extension module at `path` (already checked against its record)."""
    module_name = path.name.split(".")[0]
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise BuildError(f"cannot load the model library {path}")
    try:
        module = importlib.util.module_from_spec(spec)  # (dlopen happens here)
        spec.loader.exec_module(module)
    except (ImportError, OSError) as exc:
        raise BuildError(f"cannot load the model library {path}: {exc}") from None
    if not hasattr(getattr(module, "lib", None), "fbgm_descriptor"):
        raise BuildError(f"cannot load the model library {path}: it is not a fingerbg model library")
    return module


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
    cc = (os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc").split()  # as setuptools picks it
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


def _compile(source: CSource, module_name: str, work: Path) -> Path:
    csrc = resource_dir("csrc")
    includes, libdirs = _sundials_dirs()
    include_dirs = [str(csrc)] + includes + [d for d in SUITESPARSE_INCLUDE if Path(d).is_dir()]
    ffi = cffi.FFI()
    ffi.cdef(runtime_cdef() + "\n" + source.cdef)
    (work / "model.c").write_text(source.code)
    code, objects = source.code, []
    if len(source.code) > PARALLEL_SOURCE_BYTES:
        main, units = split_parts(source.code, os.cpu_count() or 1, main_alongside=True)
        if units:
            # The main code is a unit too, compiled with the parts; what cffi compiles itself (its
            # wrappers and the runtime) then only declares the entry points, and takes a moment.
            objects = _compile_units([main] + units, compile_flags(source), include_dirs, work)
            code = '#include "fbg_runtime.h"\n' + source.cdef
    ffi.set_source(
        module_name,
        code,
        sources=[str(csrc / "fbg_runtime.c")],
        include_dirs=include_dirs,
        library_dirs=libdirs,
        runtime_library_dirs=libdirs,
        libraries=sundials_libraries() + ["m"],
        extra_compile_args=compile_flags(source),
        extra_objects=objects,
    )
    log = work / "compiler.log"
    try:
        with captured_output(log):
            built = ffi.compile(tmpdir=str(work / "build"), verbose=False)
    except Exception as exc:  # cffi raises VerificationError, setuptools CompileError/LinkError
        text = log.read_text(errors="replace") if log.exists() else ""
        tail = "\n".join(text.strip().splitlines()[-30:])
        raise BuildError(f"the C compiler failed on the generated model ({type(exc).__name__}: {exc})\n{tail}") from None
    return Path(built)


def _library_path(key: str, root: Path) -> Path:
    """Where the library of cache key `key` lives: root/ab/abcd.../_fbg_abcd...<suffix>."""
    if not is_cache_key(key):  # a key read from a file must not lead out of the cache
        raise ValueError(f"not a cache key (64 lowercase hex digits): {key!r}")
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    return root / key[:2] / key / (f"_fbg_{key[:24]}" + suffix)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _write_manifest(library: Path) -> None:
    record = {"library": library.name, "size": library.stat().st_size, "sha256": _file_sha256(library)}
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


def _load_entry(key: str, target: Path) -> tuple[Library | None, str | None]:
    """The cached library at `target`, checked and loaded, or None and why not (no cause: there is
    no entry).  The file is checked before it is loaded, never after."""
    if not target.parent.exists():
        return None, None
    start = time.perf_counter()
    cause = _damage(target)
    if cause is None:
        try:
            module = _load(target)
        except BuildError as exc:
            cause = f"it failed to load: {exc}"
        else:
            return Library(key, target, True, time.perf_counter() - start, module), None
    return None, cause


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


def load_cached_library(key: str, cache_dir: Path | None = None) -> Library | None:
    """The library of cache key `key` if it was built before and is whole (None otherwise; a
    damaged entry is removed, with a CacheWarning)."""
    root = Path(cache_dir) if cache_dir else cache_root()
    target = _library_path(key, root)
    with _lock:
        if key in _loaded:
            known = _loaded[key]
            return Library(key, known.path, True, 0.0, known.module)
        if not target.parent.exists():
            return None
        with _entry_lock(root, key):
            library, cause = _load_entry(key, target)
            if cause is not None:
                _discard(target.parent, cause)
        if library is not None:
            _loaded[key] = library
        return library


def _install(source: CSource, target: Path) -> None:
    """Compile the library and publish its cache entry (library, record, C source, cdef) at once."""
    root, folder = target.parent.parent.parent, target.parent
    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="build-", dir=root))
    try:
        built = _compile(source, target.name.split(".")[0], work)
        staged = work / "staged"
        staged.mkdir()
        shutil.copy2(built, staged / target.name)
        _write_manifest(staged / target.name)
        shutil.copy2(work / "model.c", staged / "model.c")
        (staged / "model.h").write_text(runtime_cdef() + "\n" + source.cdef)
        folder.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(staged, folder)  # atomic: a process that does not take the lock may have won
        except OSError:
            if _damage(target) is not None:
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


def build_library(source: CSource, cache_dir: Path | None = None) -> Library:
    """The library of `source`: from the cache when a whole entry is there, else compiled and
    cached (a damaged entry is removed and built again, with a CacheWarning)."""
    key = _key(source)
    root = Path(cache_dir) if cache_dir else cache_root()
    target = _library_path(key, root)
    with _lock:
        if key in _loaded:
            known = _loaded[key]
            return Library(key, known.path, True, 0.0, known.module)
        start = time.perf_counter()
        # Concurrent compiles of one model: the first builds, the others wait and load its library.
        with _entry_lock(root, key):
            library, cause = _load_entry(key, target)
            if cause is not None:
                _discard(target.parent, cause)
            if library is None:
                _install(source, target)
                library, cause = _load_entry(key, target)
                if library is None:
                    raise BuildError(f"the library just built in {target.parent} cannot be used: {cause}")
                library = replace(library, from_cache=False, build_seconds=time.perf_counter() - start)
        _loaded[key] = library
        return library
