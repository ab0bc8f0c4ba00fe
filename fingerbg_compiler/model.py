"""Stage 7: the loaded library driven from Python.

`compile(path_or_text)` runs the whole pipeline and returns a `Model`; its
`simulate()` makes exactly one call into C per simulation: the integration
loop, the outputs and the statistics all stay in C, and the results land
directly in numpy arrays.
"""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import threading
import warnings
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from . import codegen
from .bondgraph import build_bond_graph
from .build import (
    CacheWarning,
    Library,
    build_library,
    cache_root,
    install_library,
    library_image,
    load_cached_library,
    sundials_identity,
)
from .causality import CausalBondGraph, assign_causality
from .codegen import NEWTON_FAILURE, CSource, generate_c
from .elaborate import elaborate, normalise_define, source_files
from .equations import StateEquations, derive_equations
from .errors import BuildError, Interrupted, SimulationError
from .flatten import flatten
from .info import MAX_INFO_BYTES, InvalidModelInfo, ModelInfo, check_against_library, slope, validated_info
from .progress import INTERVAL as PROGRESS_INTERVAL
from .progress import CompileProgress, RunProgress, checked_progress, no_stages
from .resources import resource_dir
from .simulation import LINEAR_SOLVERS, SENSITIVITY_METHODS, Event, Result, SensitivityRequest, Simulator, SolverOptions
from .syntax import parse_model, read_model_text
from .timescales import MIXED as MIXED_SURFACE
from .vectors import expand_vectors

if TYPE_CHECKING:
    from .reference import ReferenceModel


class CausalityWarning(UserWarning):
    """A causal preference written in the model could not be honoured."""


@dataclass(frozen=True)
class Frontend:
    """The front half of the pipeline, kept for reports (`fingerbg check`, `equations`)."""

    causal: CausalBondGraph
    equations: StateEquations
    invariants: tuple = ()  # the model's InvariantDecls (flat names), checked on the outputs


def _read(path_or_text: str | os.PathLike) -> tuple[str, str]:
    text = str(path_or_text) if not isinstance(path_or_text, os.PathLike) else None
    if text is not None and "\n" in text:
        return text, "<string>"
    path = Path(path_or_text)
    return read_model_text(path), str(path)


_FRONTENDS: "OrderedDict[str, Frontend]" = OrderedDict()  # this process's analysed models, by source key
_SOURCES: dict[tuple, CSource] = {}  # their generated C, by (the same key, generator settings)
_INFOS: dict[tuple, ModelInfo] = {}  # their ModelInfo, by (the same key, library key, where it is stored)
_FRONTENDS_KEPT = 32


# Modules that only use a compiled model (or write model text for the pipeline to read): a change
# to them leaves every cached library and ModelInfo valid, so it does not make the cache stale.
_USERS_OF_MODELS = frozenset({"analysis.py", "fitting.py", "ensemble.py", "builder.py", "report.py", "cli.py",
                              "reference.py"})


def _compiler_fingerprint() -> str:
    """A hash of the compiler's own files: a cached model is stale when the compiler changes."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        digest = hashlib.sha256()
        for folder in (Path(__file__).resolve().parent, resource_dir("templates"), resource_dir("csrc")):
            for path in sorted(folder.rglob("*")):
                if path.name in _USERS_OF_MODELS and path.parent == Path(__file__).resolve().parent:
                    continue
                if path.suffix in (".py", ".lark", ".j2", ".c", ".h") and "__pycache__" not in path.parts:
                    digest.update(path.name.encode() + b"\0" + path.read_bytes())
        _FINGERPRINT = digest.hexdigest()
    return _FINGERPRINT


_FINGERPRINT: str | None = None


def _source_key(text: str, name: str, define: dict | None = None) -> str | None:
    """A hash of the compiler, the SUNDIALS it builds against, the defines, the model text and every
    file it imports or includes (found by their import lines, on the library path), or None when
    one cannot be read (the pipeline then reports it)."""
    files = source_files(text, name)
    if files is None:
        return None
    digest = hashlib.sha256(_compiler_fingerprint().encode() + b"\0" + sundials_identity().encode())
    digest.update(repr(sorted((k, repr(v)) for k, v in normalise_define(define).items())).encode() + b"\0")
    for path, body in files:
        digest.update(path.encode() + b"\0" + body.encode() + b"\0")
    return digest.hexdigest()


def analyse(path_or_text: str | os.PathLike, define: dict | None = None) -> Frontend:
    """Model file (or text) -> causal bond graph and state equations."""
    text, name = _read(path_or_text)
    return _analysed(text, name, _source_key(text, name, define), define)


def _analysed(text: str, name: str, key: str | None, define: dict | None = None, stages=no_stages) -> Frontend:
    """The Frontend of a model text, kept for the life of the process under its source key (the
    text of the model and of its imports): compiling the same model again (another test, another
    step of a script) skips the symbolic work; the generated library is cached on disk anyway.
    `stages` names each stage to a progress display (progress.CompileProgress)."""
    if key is not None and key in _FRONTENDS:
        _FRONTENDS.move_to_end(key)
        return _FRONTENDS[key]
    with stages("parse"):
        parsed = parse_model(text, name)
    with stages("elaborate"):
        elaborated = elaborate(parsed, define)
    with stages("flatten"):
        flat = flatten(elaborated)
    with stages("vectors"):
        scalar = expand_vectors(flat)
    with stages("bond graph"):
        graph = build_bond_graph(scalar)
    with stages("causality"):
        causal = assign_causality(graph)
    with stages("equations"):
        front = Frontend(causal, derive_equations(causal), flat.invariants)
    if key is not None:
        _FRONTENDS[key] = front
        while len(_FRONTENDS) > _FRONTENDS_KEPT:
            dropped, _ = _FRONTENDS.popitem(last=False)
            for memo in (_SOURCES, _INFOS):
                for stale in [k for k in memo if k[0] == dropped]:
                    del memo[stale]
    return front


def load_equations(path_or_text: str | os.PathLike, define: dict | None = None) -> StateEquations:
    """The state equations of a model file (or text), without generating or building C."""
    return analyse(path_or_text, define).equations


def compile(path_or_text: str | os.PathLike, cache_dir: str | os.PathLike | None = None,  # noqa: A001
            define: dict | None = None, progress: bool | None = None) -> "Model":
    """Compile a model file (a path, or model text containing a newline) to a loaded `Model`.

    A model compiled before (same text, same imports, same compiler) is loaded from the cache
    without the symbolic work: what the loaded library needs from the front end (names, the
    parameter defaults, the descriptions of the switching surfaces, the Jacobian's pattern) is
    kept next to it as `ModelInfo`; the equations themselves are derived again only if asked
    for (`model.equations`, `model.reference()`).

    `define` sets the model's structural parameters (`define={"N": 16, "variant3d": True}`);
    a different define is a different model, and a different cache entry.

    `progress`: a tqdm bar naming the stage (parse, elaborate, ..., C compile): None (default) once
    the compile has taken over 2 s (a large model), True from the start, False never; the seconds
    of each stage run are in `model.compile_times` (fingerbg_compiler/progress.py)."""
    text, name = _read(path_or_text)
    stages = CompileProgress(checked_progress(progress), Path(name).name)
    try:
        model = _compile(text, name, cache_dir, define, stages)
    finally:
        stages.close()
    model.compile_times = dict(stages.times)
    return model


def _compile(text: str, name: str, cache_dir, define, stages: CompileProgress) -> "Model":
    key = _source_key(text, name, define)
    root = Path(cache_dir) if cache_dir else cache_root()
    info_path = root / "models" / key[:2] / f"{key}.json" if key is not None else None
    if key is not None and key not in _FRONTENDS and info_path.is_file():
        cached = _cached_model(info_path, root)
        if cached is not None:
            info, library = cached
            for warning in info.warnings:
                warnings.warn(warning, CausalityWarning, stacklevel=3)
            model = Model(info, library, origin=(text, name, key, define))
            model.cache_dir = root
            return model
    front = _analysed(text, name, key, define, stages)
    for diagnostic in front.causal.warnings:
        warnings.warn(diagnostic.format(), CausalityWarning, stacklevel=3)
    # The generated C depends on the equations and on the code generator's settings.
    source_key = (key, codegen.PART_SIZE) if key is not None else None
    source = _SOURCES.get(source_key) if source_key else None
    if source is None:
        with stages("C code"):
            source = generate_c(front.equations)
        if key in _FRONTENDS:
            _SOURCES[source_key] = source
    with stages("C compile"):
        library = build_library(source, root)
    info = _INFOS.get((key, library.key, info_path)) if key is not None else None
    if info is None:  # (kept per process: compiling the same model again neither encodes nor writes it)
        with stages("model info"):
            info = ModelInfo.of(front, library.key)
        if info_path is not None and info.cacheable:
            info_path.parent.mkdir(parents=True, exist_ok=True)
            staged = info_path.with_suffix(f".{os.getpid()}.tmp")
            staged.write_text(info.to_json())
            os.replace(staged, info_path)
        if key in _FRONTENDS:
            _INFOS[(key, library.key, info_path)] = info
    model = Model(info, library, front=front, source=source, origin=(text, name, key, define))
    model.cache_dir = root
    return model


def _cached_model(info_path: Path, root: Path) -> tuple[ModelInfo, Library] | None:
    """The ModelInfo kept at `info_path` and its library, both checked, or None: compile again.  An
    info file that is not what `compile` writes (or disagrees with its library's own sizes) is
    removed with a CacheWarning; a missing or damaged library is build.py's to report."""
    try:
        with open(info_path, "rb") as f:
            text = f.read(MAX_INFO_BYTES + 1)
        if len(text) > MAX_INFO_BYTES:
            raise InvalidModelInfo(f"it is larger than {MAX_INFO_BYTES} bytes")
        info = validated_info(text.decode("utf-8"))
        library = load_cached_library(info.library_key, root)
        if library is None:
            return None
        check_against_library(info, library.shape())
    except OSError:
        return None  # unreadable (or removed meanwhile): compile again, which writes it anew
    except (InvalidModelInfo, UnicodeDecodeError) as exc:
        warnings.warn(CacheWarning(f"damaged cache entry {info_path}: {exc}; it was removed and the model "
                                   "is compiled again"), stacklevel=4)
        info_path.unlink(missing_ok=True)
        return None
    return info, library


PORTABLE_FORMAT = 1  # of a pickled or saved model
SAVED_MANIFEST = "fingerbg-model.json"  # in the file Model.save writes, beside model.so and runtime.so


# The models this process restored last, by what they were restored from: the same model arriving
# again is the model already here.  A Dask worker receives a model again at each simulate_many
# (the scheduler's active memory manager drops the copies beyond one between calls), and a new
# Model evaluates its parameter defaults at its first run again (the planar finger: 7 ms to
# unpickle, 20 ms more in its first run).
_RESTORED: "OrderedDict[tuple, Model]" = OrderedDict()
_RESTORED_KEPT = 4
_RESTORING = threading.Lock()  # (a Dask worker unpickles on its event loop and in its task threads)


def _restore(state: dict) -> "Model":
    """The model of `Model._portable()`: its libraries from this process or the local cache when there,
    else installed into the cache from their bytes (no compiler runs); the model itself when this
    process restored it lately."""
    if not isinstance(state, dict) or state.get("format") != PORTABLE_FORMAT:
        raise BuildError(f"not a saved fingerbg model of format {PORTABLE_FORMAT}")
    seen = tuple(v if isinstance(v, str) else repr(v)
                 for v in (state.get(k) for k in ("key", "runtime_key", "sundials", "info", "origin")))
    with _RESTORING:
        model = _RESTORED.get(seen)
        if model is None:
            model = _restored(state)
            _RESTORED[seen] = model
            while len(_RESTORED) > _RESTORED_KEPT:
                _RESTORED.popitem(last=False)
        _RESTORED.move_to_end(seen)
    return model


def _restored(state: dict) -> "Model":
    here = sundials_identity()
    if state["sundials"] != here:
        raise BuildError(f"this model was compiled against SUNDIALS {state['sundials']!r} (prefix|version), and "
                         f"this machine builds against {here!r}: compile the model here instead")
    try:
        info = validated_info(state["info"])
        if info.library_key != state["key"]:
            raise InvalidModelInfo("it belongs to another library")
        library = install_library(state)
        check_against_library(info, library.shape())
    except InvalidModelInfo as exc:
        raise BuildError(f"the saved model's information is damaged: {exc}") from None
    return Model(info, library, origin=tuple(state["origin"]) if state.get("origin") else None)


def load(path: str | os.PathLike) -> "Model":
    """A model written by `Model.save` (loads, like a pickle, native code: only open files you trust)."""
    try:
        with zipfile.ZipFile(path) as archive:
            state = json.loads(archive.read(SAVED_MANIFEST))
            state["model"], state["runtime"] = archive.read("model.so"), archive.read("runtime.so")
    except (zipfile.BadZipFile, KeyError, ValueError) as exc:
        raise BuildError(f"{path} is not a model saved by Model.save ({exc})") from None
    return _restore(state)


MAX_EVENTS = 10_000  # events kept per simulation (all are counted in stats["n_events"])

_SOLVER_TEXT = {name: f"CVODE BDF, Newton, {name} (C)" for name in LINEAR_SOLVERS}  # stats["solver"]
_STAT_FIELDS = ("steps", "rhs_evals", "jac_evals", "err_test_fails", "nonlin_iters", "nonlin_conv_fails",
                "lin_rhs_evals", "last_order", "last_step", "lin_setups", "time_total", "time_rhs", "time_jac",
                "band_upper", "band_lower", "lu_fallbacks", "refinements", "refined_intervals", "refine_unresolved",
                "refine_tightest")


def _buffer_maker(ffi):
    """ffi.from_buffer, called as f(ffi.typeof("double[]"), array): its backend function with the type
    resolved once costs half as much (0.43 against 0.87 us), its Python wrapper being the rest."""
    return getattr(getattr(ffi, "_backend", None), "from_buffer", None) or ffi.from_buffer


class _RunStatistics:
    """What a compiled run leaves besides its rows: its own fbg_stats, the events copied out of its
    thread's buffers, its warnings and sensitivities.  `as_dict()` makes result.stats of them, when
    it is first read (simulation.Result._of_run): a short run builds no dict nobody reads."""

    __slots__ = ("stats", "surfaces", "event_times", "event_codes", "sensitive", "warnings", "sensitivities")

    def __init__(self, stats, surfaces: tuple) -> None:
        self.stats, self.surfaces = stats, surfaces
        self.event_times = self.event_codes = None  # (none stored)
        self.sensitive, self.warnings, self.sensitivities = False, [], None

    def as_dict(self) -> dict:
        stats = self.stats
        info = {name: getattr(stats, name) for name in _STAT_FIELDS}
        info["linear_solver"] = LINEAR_SOLVERS[stats.linear_solver]
        info["n_events"] = stats.n_events
        codes = self.event_codes
        info["events"] = [Event(float(t), int(c) if c >= 0 else -int(c) - 1, 1 if c >= 0 else -1,
                                self.surfaces[c if c >= 0 else -c - 1])
                          for t, c in zip(self.event_times, codes)] if codes is not None else []
        info["solver"] = _SOLVER_TEXT[info["linear_solver"]]
        if self.sensitive:
            info.update(sens_rhs_evals=stats.sens_rhs_evals, sens_err_test_fails=stats.sens_err_test_fails,
                        sens_jumps=stats.sens_jumps)
        return info


class _Caller:
    """What one thread keeps from one simulate() of a Model to the next: the runtime's workspace
    (the SUNDIALS objects, restarted instead of made anew: fbg_simulate_in), the options structure,
    the event buffers, the progress watch and the buffers of the last vectors passed, so that a short
    run allocates little more than its results and its own statistics structure (kept by its Result).
    One per thread (Model._caller): a workspace serves one thread."""

    def __init__(self, ffi, lib, n_surfaces: int, invariants: tuple = ()) -> None:
        self.workspace = ffi.gc(lib.fbg_workspace_new(), lib.fbg_workspace_free)  # (NULL: each run its own)
        self.descriptor = lib.fbgm_descriptor()
        self.options = ffi.new("fbg_options *")
        self.stats_type = ffi.typeof("fbg_stats *")  # (each run its own: its Result keeps it for result.stats)
        self.new = getattr(getattr(ffi, "_backend", None), "newp", None) or ffi.new
        self.buffer, self.double = _buffer_maker(ffi), ffi.typeof("double[]")
        self.event_times = np.zeros(MAX_EVENTS if n_surfaces else 1)
        self.event_codes = np.zeros(self.event_times.size, dtype=np.intc)
        self.options.event_times = ffi.from_buffer("double[]", self.event_times)
        self.options.event_surfaces = ffi.from_buffer("int[]", self.event_codes)
        self.options.max_events = self.max_events = self.event_times.size if n_surfaces else 0
        self._written: SolverOptions | None = None  # the settings in self.options
        self._profile = False  # self.options.profile
        self._atol = None  # (kept alive while self.options points into it)
        self._watch = RunProgress(ffi, False, 0.0, 0.0)  # this thread's, started again at each run
        self._watching = False  # whether self.options has the progress callback
        # the last parameter vector and initial state passed (a run at the defaults passes the
        # ones the model keeps, Simulator._parameters_of_run) with their cffi buffers
        self._p, self._x0 = (None, None), (None, None)
        self._ffi = ffi
        # the invariants for the runtime's refinement (fbg_options.invariants; alive with this caller)
        self._invariants = ffi.new("fbg_invariant[]", [(0 if kind == "constant" else 1, value, tol)
                                                       for _, kind, value, tol, _ in invariants] or 1)
        self.options.invariants = self._invariants
        self.options.n_invariants = len(invariants)

    def options_for(self, options: SolverOptions, profile: bool):
        """self.options holding `options` and `profile` (each written again only when it changes)."""
        if profile is not self._profile:
            self.options.profile = int(profile)
            self._profile = profile
        if options is not self._written:
            o, atol = self.options, np.ascontiguousarray(options.atol)
            o.rtol = options.rtol
            o.atol = self._ffi.from_buffer("double[]", atol)
            o.n_atol = atol.size
            o.max_steps = options.max_steps
            o.h_init = options.h_init
            o.h_max = options.h_max
            o.max_order = options.max_order
            o.linear_solver = LINEAR_SOLVERS.index(options.linear_solver)  # same order as FBG_LINSOL_*
            o.max_events_per_interval = options.max_events_per_interval
            o.delta_gamma_max = options.delta_gamma_max
            o.lsetup_frequency = options.lsetup_frequency
            o.stability_limit_detection = {None: 0, True: 1, False: -1}[options.stability_limit_detection]
            o.max_refinements = options.max_refinements
            self._written, self._atol = options, atol
        return self.options

    def vectors(self, p: np.ndarray, x0: np.ndarray) -> tuple:
        """The cffi buffers of `p` and `x0`, made again only for other arrays than the last run's
        (a buffer is a view: it shows the array as it is now)."""
        if p is not self._p[0]:
            self._p = (p, self.buffer(self.double, p))
        if x0 is not self._x0[0]:
            self._x0 = (x0, self.buffer(self.double, x0))
        return self._p[1], self._x0[1]

    def progress(self, show: bool | None, t0: float, t_end: float) -> RunProgress | None:
        """The progress watch of a run (`show` False: none, None: a bar once the run takes long, True:
        from the start), with self.options calling it (written only when that changes)."""
        watching = show is not False
        if watching != self._watching:
            o = self.options
            if watching:
                o.progress, o.progress_user, o.progress_interval = (self._watch.callback, self._watch.handle,
                                                                    PROGRESS_INTERVAL)
            else:
                o.progress = o.progress_user = self._ffi.NULL
            self._watching = watching
        if not watching:
            return None
        self._watch.start(show, t0, t_end)
        return self._watch


class Model(Simulator):
    """A compiled model: `simulate()` runs CVODE in C; `reference()` gives the pure-Python twin."""

    def __init__(self, info: "ModelInfo", library: Library, front: Frontend | None = None,
                 source: CSource | None = None, origin: tuple | None = None) -> None:
        super().__init__(info.state_names, info.parameter_names, info.output_names, info.default_functions(),
                         info.width_functions(), info.input_names, info.units())
        self.info = info
        self.library = library
        self._ffi, self._lib = library.ffi, library.lib
        self._buffer, self._double = _buffer_maker(self._ffi), self._ffi.typeof("double[]")
        self._front, self._source, self._origin = front, source, origin
        self._sensitivity_library: Library | None = None  # built when a run first asks for sensitivities
        self.cache_dir: Path | None = None  # where compile() keeps the libraries (None: cache_root())
        self._threads = threading.local()  # per thread: its _Caller (the runtime's workspace and buffers)
        self._mixed_surfaces: list[int] | None = None  # the surfaces of MIXED_SURFACE kind
        self._profiling = False  # profile(): the run times its callbacks (fbg_options.profile)
        self.compile_times: dict[str, float] = {}  # the seconds of each stage compile() ran (progress.py)

    def simulate_many(self, param_sets, *, initial=None, workers=None, client=None, progress=True, reduce=None,
                      store=None, **simulate_kwargs):
        """Many runs of `simulate(**simulate_kwargs)`, one per parameter set, as an `Ensemble`.

        `param_sets`: a dict of arrays (zipped run by run; a single number is used by every run), a
        list of dicts (one per run) or `fingerbg_compiler.grid(...)` (every combination).  `initial`:
        one dict for every run or a list of dicts, one per run.  The runs go to a thread pool with
        `workers` threads (default one per core), or with `client` (a dask.distributed.Client) to
        its workers in batches (start the cluster under `dask.config.set(fb.DASK_SETTINGS)`: Dask's
        profiler and monitors otherwise take ~12 % of two cores).  A failed run keeps its error in
        `ensemble.errors` and the others go on.  `reduce="final"` (or a function of the Result
        returning a dict of numbers) keeps only that of each run; `store="out.zarr"` writes the runs
        to a Zarr store batch by batch.  Ctrl-C raises `fingerbg_compiler.Interrupted` whose `.result` is the Ensemble of the runs
        finished so far, the others marked cancelled.  See fingerbg_compiler/ensemble.py."""
        from .ensemble import simulate_many
        return simulate_many(self, param_sets, initial=initial, workers=workers, client=client, progress=progress,
                             reduce=reduce, store=store, **simulate_kwargs)

    def __repr__(self) -> str:
        where = f"{self._origin[1]}: " if self._origin else ""
        inputs = f"{len(self.input_names)} inputs, " if self.input_names else ""
        return (f"<Model {where}{len(self.state_names)} states, {len(self.parameter_names)} parameters, {inputs}"
                f"{len(self.output_names)} outputs>")

    def _repr_html_(self) -> str:
        from .ensemble import model_html
        return model_html(self)

    @property
    def front(self) -> Frontend:
        """The causal bond graph and the equations (derived again for a model loaded from the cache)."""
        if self._front is None:
            if self._origin is None:
                raise BuildError("this model was loaded without its model text: its equations are not known here")
            self._front = _analysed(*self._origin)  # the text the library was built from
        return self._front

    def __reduce__(self):
        """A model pickles as its libraries' keys and bytes, its ModelInfo, the SUNDIALS it was built
        against and its model text: unpickled elsewhere it needs neither the compiler nor the files."""
        return _restore, (self._portable(),)

    def _portable(self) -> dict:
        if not self.info.cacheable:
            raise pickle.PicklingError("this model cannot be pickled: a parameter default is an expression "
                                       "the model information cannot write (see info.encoded_defaults)")
        return {"format": PORTABLE_FORMAT, "sundials": sundials_identity(), "info": self.info.to_json(),
                "origin": list(self._origin) if self._origin else None, **library_image(self.library)}

    def save(self, path: str | os.PathLike) -> None:
        """Write the model as one self-contained file (a zip of its libraries and information) for
        `fingerbg_compiler.load`, on this machine or another with the same SUNDIALS."""
        state = self._portable()
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("model.so", state.pop("model"))
            archive.writestr("runtime.so", state.pop("runtime"))
            archive.writestr(SAVED_MANIFEST, json.dumps(state))

    @property
    def equations(self) -> StateEquations:
        """The symbolic state equations (sympy) the library was generated from."""
        return self.front.equations

    @property
    def causal(self) -> CausalBondGraph:
        """The bond graph with its causal strokes (`fingerbg check` prints it)."""
        return self.front.causal

    @property
    def source(self) -> CSource:
        """The generated C source of the model."""
        if self._source is None:
            self._source = generate_c(self.equations)
        return self._source

    @property
    def warnings(self) -> tuple:
        """The causality warnings (causal preferences of the model that could not be honoured)."""
        return self.causal.warnings

    def reference(self, method: str = "cvode") -> "ReferenceModel":
        """The pure-Python simulator of the same equations (`method` "cvode" or "scipy")."""
        from .reference import ReferenceModel

        reference = ReferenceModel(self.equations, method=method)
        reference.invariants = self.invariants
        reference.units, reference.result_units = self.units, self.result_units
        return reference

    @property
    def invariants(self) -> tuple:
        """The model's invariants: (name, kind, value index, tolerance index, where) each."""
        return self.info.invariants

    def invariant_check(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The C runtime's check of the invariants on the output rows (fbg_check_invariants)."""
        ffi, n = self._ffi, len(self.info.invariants)
        table = ffi.new("fbg_invariant[]", [(0 if kind == "constant" else 1, value, tol)
                                            for _, kind, value, tol, _ in self.info.invariants])
        y = np.ascontiguousarray(y, dtype=float)
        counts, first, worst = (np.zeros(n, dtype=np.intc) for _ in range(3))
        excess = np.zeros(n)
        self._lib.fbg_check_invariants(table, n, ffi.from_buffer("double[]", y), y.shape[0], y.shape[1],
                                       *(ffi.from_buffer("int[]", a) for a in (counts, first, worst)),
                                       ffi.from_buffer("double[]", excess))
        return counts, first, worst, excess

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        """The initial state for the parameter vector `p`, computed in C."""
        x0 = np.zeros(len(self.state_names))
        self._lib.fbgm_initial(self._buffer(self._double, p), self._buffer(self._double, x0))
        return x0

    def _with_modes(self, t: float, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Parameters followed by the modes of the switching surfaces at (t, x), as the C code reads them."""
        n = len(self.info.surfaces)
        if not n:
            return p
        modes = np.zeros(n)
        ffi = self._ffi
        self._lib.fbgm_init_modes(float(t), ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", p),
                                  ffi.from_buffer("double[]", modes))
        return np.concatenate([p, modes])

    def rhs(self, t: float, x: ArrayLike, params: dict | None = None) -> np.ndarray:
        """One evaluation of dx/dt in C (for checks and profiling), with the modes of (t, x)."""
        x = np.ascontiguousarray(x, dtype=float)
        p = self._with_modes(t, x, self.parameter_vector(params))
        xdot = np.zeros(len(self.state_names))
        ffi = self._ffi
        self._lib.fbgm_rhs(float(t), ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", p),
                           ffi.from_buffer("double[]", xdot))
        return xdot

    def jacobian(self, t: float, x: ArrayLike, params: dict | None = None) -> np.ndarray:
        """The analytic Jacobian df/dx at (t, x), evaluated in C, as a dense array."""
        x = np.ascontiguousarray(x, dtype=float)
        p = self._with_modes(t, x, self.parameter_vector(params))
        rows, cols = self.info.jacobian_rows, self.info.jacobian_cols
        values = np.zeros(max(len(rows), 1))
        ffi = self._ffi
        self._lib.fbgm_jacobian(float(t), ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", p),
                                ffi.from_buffer("double[]", values))
        n = len(self.state_names)
        dense = np.zeros((n, n))
        dense[list(rows), list(cols)] = values[:len(rows)]
        return dense

    def profile(self, t_end: float = 1.0, dt: float | None = None, params: dict | None = None,
                linear_solver: str = "auto", repeats: int = 2000, **options) -> dict:
        """Where the time of one simulation goes: the cost of one right-hand-side and one Jacobian
        evaluation (ns, measured in C), the callbacks' share of the simulation's wall time (timed in
        C during the run), and the linear solver's share estimated from its measured cost per
        factorization and solve times CVODE's counts; the rest is CVODE itself."""
        self._profiling = True
        try:
            result = self.simulate(t_end=t_end, dt=dt, params=params, linear_solver=linear_solver, **options)
        finally:
            self._profiling = False
        s = result.stats
        x = np.ascontiguousarray(result.states[len(result.t) // 2], dtype=float)
        p = self._with_modes(float(result.t[len(result.t) // 2]), x, self.parameter_vector(params))
        out = np.zeros(4)
        ffi = self._ffi
        rc = self._lib.fbgm_profile_kernels(ffi.from_buffer("double[]", p), float(result.t[len(result.t) // 2]),
                                            ffi.from_buffer("double[]", x), LINEAR_SOLVERS.index(s["linear_solver"]),
                                            int(repeats), ffi.from_buffer("double[]", out))
        if rc != 0:
            raise SimulationError(f"profiling the {s['linear_solver']} linear solver failed (code {rc})", rc,
                                  "FBG_ERR_ALLOC" if rc == -1002 else "FBG_ERR_BAD_INPUT", float(result.t[-1]))
        out = [float(v) for v in out]
        total = s["time_total"]
        linear = s["lin_setups"] * out[2] + s["nonlin_iters"] * out[3]
        return {
            "linear_solver": s["linear_solver"], "steps": s["steps"], "rhs_evals": s["rhs_evals"],
            "jac_evals": s["jac_evals"], "lin_setups": s["lin_setups"],
            "rhs_ns": out[0] * 1e9, "jacobian_ns": out[1] * 1e9, "lin_setup_ns": out[2] * 1e9,
            "lin_solve_ns": out[3] * 1e9, "simulation_s": total,
            "share_rhs": s["time_rhs"] / total if total else 0.0,
            "share_jacobian": s["time_jac"] / total if total else 0.0,
            "share_linear_solver": linear / total if total else 0.0,
            "share_cvode_rest": max(0.0, 1 - (s["time_rhs"] + s["time_jac"] + linear) / total) if total else 0.0,
        }

    def _switching_warnings(self, stats, options: SolverOptions, stored: int) -> list[str]:
        """What `result.warnings` says about the switching: events not kept, and surfaces whose
        crossings may have been missed (see fingerbg_compiler/timescales.py)."""
        notes = []
        if stats.n_events > stored and stored:
            notes.append(f"result.events holds the first {stored} of {stats.n_events} switching events "
                         f"(result.events_truncated); stats['n_events'] counts them all")
        if stats.unresolved_surface >= 0:
            k = stats.unresolved_surface
            notes.append(f"switching surface {k} ({self.info.surfaces[k]}) changes faster than its crossings can "
                         f"be followed from t = {stats.unresolved_t:.9g} on; crossings closer together than one "
                         f"solver step may have been missed")
        if self._mixed_surfaces is None:
            self._mixed_surfaces = [k for k in range(len(self.info.surfaces))
                                    if self._lib.fbgm_surface_kind(k) == MIXED_SURFACE]
        for k in () if options.h_max else self._mixed_surfaces:
            notes.append(f"switching surface {k} ({self.info.surfaces[k]}) depends on the states and on t, not as a "
                         f"rational function of t: two of its crossings within one solver step would go unseen; bound "
                         f"the step with h_max below its time scale to be sure")
        return notes

    # ---- forward sensitivities (docs/analysis.md; the C side in csrc/fbg_runtime.c) ----

    supports_sensitivities = True

    def default_slope(self, i: int, values: np.ndarray, tangent: dict) -> float:
        """d default_i / d theta, exactly, by forward differentiation of its tree (info.slope)."""
        entry = self.info.defaults[i]
        if isinstance(entry, (list, tuple)) and not callable(entry[0]):
            tree, used = entry
            return slope(tree, {j: values[j] for j in used}, tangent)[1]
        return super().default_slope(i, values, tangent)

    def sensitivity_library(self) -> Library:
        """The model's library with the derivatives forward sensitivities need (codegen.generate_c
        with sensitivities): built from the equations the first time (derived again for a model
        loaded from the cache), then found in the cache by the key kept beside the model's."""
        if self._sensitivity_library is not None:
            return self._sensitivity_library
        from .build import is_cache_key

        root = self.cache_dir or cache_root()
        key = self._origin[2] if self._origin else None
        pointer = root / "models" / key[:2] / f"{key}.sensitivities" if key else None
        library = None
        if pointer is not None and pointer.is_file():
            kept = pointer.read_text().strip()
            library = load_cached_library(kept, root) if is_cache_key(kept) else None
        if library is None:
            library = build_library(generate_c(self.equations, sensitivities=True), root)
            if pointer is not None:
                pointer.parent.mkdir(parents=True, exist_ok=True)
                staged = pointer.with_suffix(f".{os.getpid()}.tmp")
                staged.write_text(library.key)
                os.replace(staged, pointer)
        d = library.lib.fbgm_descriptor()
        if (d.n_states, d.n_params, d.n_outputs, d.n_modes) != (
                len(self.state_names), len(self.parameter_names) + len(self.input_names), len(self.output_names),
                len(self.info.surfaces)) \
                or d.dfdp.values == self._ffi.NULL:
            raise BuildError("the library built for sensitivities does not match the model (compile it again)")
        self._sensitivity_library = library
        return library

    def _sensitivity_struct(self, lib, request: SensitivityRequest, x0: np.ndarray, p: np.ndarray, t0: float,
                            rows: int):
        """The fbg_sensitivity of a run, the arrays it points to (kept alive by the caller) and the
        result arrays.  s0 = dx0/dp v_k from the generated dx0/dp, 0 for states given in `initial`."""
        ffi = self._ffi
        d = lib.fbgm_descriptor()
        n, n_sens = len(self.state_names), len(request.names)
        values = np.zeros(max(d.dx0dp.nnz, 1))
        d.dx0dp.values(t0, ffi.from_buffer("double[]", x0), ffi.from_buffer("double[]", p),
                       ffi.from_buffer("double[]", values))
        colptr = np.array(ffi.unpack(d.dx0dp.colptr, len(p) + 1))
        rowind = np.array(ffi.unpack(d.dx0dp.rowind, d.dx0dp.nnz), dtype=int)
        dx0dp = np.zeros((n, len(p)))
        dx0dp[rowind, np.repeat(np.arange(len(p)), np.diff(colptr))] = values[:d.dx0dp.nnz]
        s0 = request.directions @ dx0dp.T  # (n_sens, n)
        s0[:, list(request.held_initial)] = 0.0
        arrays = [np.ascontiguousarray(request.directions), np.ascontiguousarray(s0),
                  np.ascontiguousarray(request.scale, dtype=float),
                  np.zeros((rows, n_sens, n)), np.zeros((rows, n_sens, len(self.output_names)))]
        spec = ffi.new("fbg_sensitivity *")
        spec.n_sens = n_sens
        spec.directions, spec.s0, spec.scale = (ffi.from_buffer("double[]", a) for a in arrays[:3])
        spec.method = SENSITIVITY_METHODS.index(request.method)
        spec.no_error_control = 0 if request.error_control else 1
        spec.xs_out = ffi.from_buffer("double[]", arrays[3])
        spec.ys_out = ffi.from_buffer("double[]", arrays[4]) if self.output_names else ffi.NULL
        return spec, arrays

    def _sensitivity_warnings(self, stats) -> list[str]:
        if not stats.sens_grazing:
            return []
        k = stats.sens_grazing_surface
        return [f"sensitivities: {stats.sens_grazing} switch{'es' if stats.sens_grazing > 1 else ''} crossed tangentially "
                f"(the first of switching surface {k} ({self.info.surfaces[k]}) at t = {stats.sens_grazing_t:.9g}), "
                "where the time of the switch has no derivative: the sensitivities went on without a jump there"]

    def refinement_blocker(self, sensitive: bool) -> str | None:
        """Why this model's runs cannot be refined on their invariants (None: they can; the runtime
        refuses the same cases, check_refinement in csrc/fbg_runtime.c)."""
        if sensitive:
            return "refinement cannot be combined with sensitivities (a refined interval would need them restored too)"
        try:
            return self._refinement_blocker  # (found once: simulate() asks at every call)
        except AttributeError:
            pass
        blocker = None
        if not any(kind == "constant" for _, kind, _, _, _ in self.info.invariants):
            blocker = "the model declares no `constant(value, tolerance)` invariant to refine on"
        elif self._lib.fbgm_descriptor().n_timed > 0:
            blocker = "refinement is not supported for models with switching surfaces of time alone"
        self._refinement_blocker = blocker
        return blocker

    def _caller(self) -> "_Caller":
        """This thread's `_Caller` of the model (made at its first simulate())."""
        caller = getattr(self._threads, "caller", None)
        if caller is None:
            caller = self._threads.caller = _Caller(self._ffi, self._lib, len(self.info.surfaces), self.info.invariants)
        return caller

    def _integrate(self, times: np.ndarray, x0: np.ndarray, p: np.ndarray, options: SolverOptions, t0: float,
                   progress: bool | None = False, sensitivity: SensitivityRequest | None = None,
                   inputs: list | None = None):
        """`progress`: False, no callback; None, a bar once the run takes long; True, a bar from the
        start (fingerbg_compiler/progress.py).  With a callback Ctrl-C raises Interrupted.
        `sensitivity`: the run goes to the sensitivity library (with objects of its own, not this
        thread's workspace) and run.sensitivities holds the state and output sensitivities."""
        lib = self._lib
        try:
            caller = self._threads.caller
        except AttributeError:
            caller = self._caller()
        buffer, double = caller.buffer, caller.double
        descriptor, workspace = caller.descriptor, caller.workspace
        n = len(times)
        # the runtime writes every row it reaches (two arrays cost less than views into one)
        states, outputs = np.empty((n, len(self.state_names))), np.empty((n, len(self.output_names)))
        opts = caller.options_for(options, self._profiling)
        # (opts.inputs and opts.sensitivity are NULL between runs: set for this run only)
        keep = self._input_tables(opts, inputs) if inputs is not None else None  # (alive through the run)
        if sensitivity is not None:
            sensitivity_lib = self.sensitivity_library().lib
            descriptor, workspace = sensitivity_lib.fbgm_descriptor(), self._ffi.NULL
            sens_spec, sens_arrays = self._sensitivity_struct(sensitivity_lib, sensitivity, x0, p, t0, n)
            opts.sensitivity = sens_spec  # (a struct field does not keep cffi's owner alive: sens_spec does)
        stats = caller.new(caller.stats_type)
        p_pointer, x0_pointer = caller.vectors(p, x0)
        watch = caller.progress(progress if n else False, t0, float(times[-1]) if n else t0)
        try:
            flag = lib.fbg_simulate_in(workspace, descriptor, p_pointer, x0_pointer, t0, buffer(double, times), n,
                                       opts, buffer(double, states), buffer(double, outputs), stats)
        finally:
            if watch is not None and watch.bar:  # (a bar shown; none is the short run's case)
                watch.close()
            if inputs is not None or sensitivity is not None:
                opts.inputs = opts.sensitivity = self._ffi.NULL  # (this thread's options serve its next run)
        del keep
        run = _RunStatistics(stats, self.info.surfaces)
        if self.info.surfaces:
            stored = min(stats.n_events, caller.max_events)
            if stored:  # (copied: this thread's buffers serve its next run)
                run.event_times = caller.event_times[:stored].copy()
                run.event_codes = caller.event_codes[:stored].copy()
            run.warnings = self._switching_warnings(stats, options, stored)
        if sensitivity is not None:
            run.sensitive, run.sensitivities = True, (sens_arrays[3], sens_arrays[4])
            run.warnings = run.warnings + self._sensitivity_warnings(stats)
        if flag != 0:
            self._raise_failure(flag, stats, run, times, states, outputs)
        return states, outputs, run

    def _raise_failure(self, flag: int, stats, run: "_RunStatistics", times, states, outputs) -> None:
        """The SimulationError (or Interrupted) of a failed run, with the rows written up to then."""
        written = stats.n_written
        info = run.as_dict()
        info["warnings"] = run.warnings
        if run.sensitivities is not None:
            info["sensitivities"] = run.sensitivities
        partial = Result(times[:written], self.state_names, self.output_names, states[:written],
                         outputs[:written], info, units=self.result_units)
        ffi, lib = self._ffi, self._lib
        message = ffi.string(stats.message).decode(errors="replace")
        if flag == lib.FBG_ERR_INTERRUPTED:
            raise Interrupted(f"simulate: {message}; .result holds the {written} rows up to then", partial)
        if flag == lib.FBG_ERR_CHATTER and 0 <= stats.last_surface < len(self.info.surfaces):
            k = stats.last_surface
            message = message.replace(f"surface {k} ", f"surface {k} ({self.info.surfaces[k]}) ", 1)
        loop = stats.rhs_fail_code - NEWTON_FAILURE
        if 0 <= loop < len(self.info.newton_loops):
            message = f"Newton's method did not converge in the {self.info.newton_loops[loop]}; " + message
        raise SimulationError(message, flag, ffi.string(stats.flag_name).decode(errors="replace"), stats.t_solver,
                              partial)

    def _input_tables(self, opts, inputs: list) -> list:
        """opts.inputs: one fbg_input_table per input (n = 0: it keeps its value in p)."""
        ffi = self._ffi
        tables = ffi.new("fbg_input_table[]", len(inputs))
        keep = [tables]
        for table, given in zip(tables, inputs):
            if given is None:
                continue
            t, v = np.ascontiguousarray(given.t), np.ascontiguousarray(given.values)
            keep += [t, v]
            table.n, table.interpolation = t.size, self._lib.FBG_INPUT_HOLD if given.hold else self._lib.FBG_INPUT_LINEAR
            table.t, table.v = ffi.from_buffer("double[]", t), ffi.from_buffer("double[]", v)
        opts.inputs = tables
        return keep

    # ---- analysis about a point (fingerbg_compiler/analysis.py); `pm`: parameters then modes ----

    def mode_vector(self, t: float, x, p: np.ndarray) -> np.ndarray:
        """The modes of the switching surfaces at (t, x) from their live conditions (fbgm_init_modes)."""
        return self._with_modes(t, np.ascontiguousarray(x, dtype=float), p)[len(p):].copy()

    def _at_point(self, entry, size: int, t: float, x, pm: np.ndarray) -> np.ndarray:
        """One generated function of (t, x, params and modes), its failure code as NaN."""
        x = np.ascontiguousarray(x, dtype=float)
        pm = np.ascontiguousarray(pm, dtype=float)
        out = np.zeros(max(size, 1))
        ffi = self._ffi
        rc = entry(float(t), ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", pm),
                   ffi.from_buffer("double[]", out))
        return np.full(size, np.nan) if rc else out[:size]

    def rhs_with_modes(self, t: float, x, pm: np.ndarray) -> np.ndarray:
        """dx/dt with the switching modes given (after the parameters), not those of (t, x)."""
        return self._at_point(self._lib.fbgm_rhs, len(self.state_names), t, x, pm)

    def outputs_with_modes(self, t: float, x, pm: np.ndarray) -> np.ndarray:
        """The outputs at (t, x) with the switching modes given (NaN if they cannot be evaluated)."""
        return self._at_point(self._lib.fbgm_outputs, len(self.output_names), t, x, pm)

    def jacobian_with_modes(self, t: float, x, pm: np.ndarray) -> np.ndarray:
        """df/dx (dense) with the switching modes given."""
        rows, cols = self.info.jacobian_rows, self.info.jacobian_cols
        values = self._at_point(self._lib.fbgm_jacobian, len(rows), t, x, pm)
        n = len(self.state_names)
        dense = np.zeros((n, n))
        dense[list(rows), list(cols)] = values
        return dense

    def linearize(self, x=None, u=None, params: dict | None = None, t: float | None = None, outputs=None):
        """A, B, C, D about (x, u, params, t): see fingerbg_compiler/analysis.py."""
        from .analysis import linearize

        return linearize(self, x, u, params, t, outputs)

    def steady_state(self, params: dict | None = None, guess=None, fixed: dict | None = None, **options):
        """An equilibrium near `guess`, `fixed` states held: see fingerbg_compiler/analysis.py."""
        from .analysis import steady_state

        return steady_state(self, params, guess, fixed, **options)

    def export_fmu(self, path: str | os.PathLike, kind: str = "both", fmi: str | int = "2") -> Path:
        """Write the model as an FMI 2.0 or 3.0 FMU (`fmi` "2" or "3"; `kind` "me", "cs" or "both"),
        with analytic directional derivatives: see fingerbg_compiler/fmu.py and docs/fmu.md."""
        from .fmu import export_fmu

        return export_fmu(self, path, kind=kind, fmi=fmi)
