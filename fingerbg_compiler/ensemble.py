"""Many runs of one model, and results as xarray, pandas and plots.

    runs = model.simulate_many(fb.grid(F_EDC=np.linspace(1, 8, 64), mu_hook=[0, 0.1]), t_end=1)
    runs.to_xarray()    # Dataset (run, time): swept parameters as coordinates on run
    runs.final()        # the last values of each run (an Ensemble without time)
    runs.errors         # [RunError(run, params, error)]: the failed runs; the others are kept

Every run is one `simulate()` call (so it gives bit for bit what a serial call gives).  By
default the runs go to a thread pool, one thread per core: the C call releases the GIL.  With
`client=` (a `dask.distributed.Client`) they go in batches to the Dask workers, the model sent
once per worker (`client.scatter`), each worker kept one batch ahead from here; a cluster
started under `dask.config.set(DASK_SETTINGS)` spends less of its cores on its own clocks.  The
results land in one float64 block (runs x time x variables); `reduce=` keeps only what is asked
of each run, and `store=` writes them to a Zarr store batch by batch instead (through xarray), so
that no process holds them all.

The conversions of one `Result` (`to_xarray`, `to_pandas`, `plot`, its summaries) and the
display of a `Model` live here too; xarray, pandas, tqdm, Dask and matplotlib are optional
(the extras `[dask]` and `[plot]`), imported only when asked for.
"""
from __future__ import annotations

import html
import importlib
import inspect
import math
import os
import pickle
import threading
import warnings
import weakref
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import FingerbgError, Interrupted
from .simulation import (
    ArgumentError,
    InvariantWarning,
    Result,
    SimulationWarning,
    brief,
    time_grid,
    vector_entries,
    whole_number,
)

OK, FAILED, CANCELLED = 0, 1, 2
STATUS = ("ok", "failed", "cancelled")  # by code
# The numbers of Result.stats kept per run (Ensemble.stats) and summed in the Dataset's attributes.
STAT_NAMES = ("steps", "rhs_evals", "jac_evals", "err_test_fails", "nonlin_iters", "nonlin_conv_fails",
              "lin_setups", "n_events", "time_total")
COORDINATES = ("run", "time", "status")  # names of the Dataset's own coordinates

# ------------------------------------------------------------------------------------ optional packages

# module -> (what pip installs, the extra of fingerbg_compiler that brings it)
_EXTRAS = {"xarray": ("xarray", "dask"), "pandas": ("pandas", "dask"), "zarr": ("zarr", "dask"),
           "dask.distributed": ("dask[distributed]", "dask"), "tqdm": ("tqdm", "dask"),
           "pyarrow": ("pyarrow", "dask"), "h5netcdf": ("h5netcdf", "dask"),
           "matplotlib.pyplot": ("matplotlib", "plot"), "matplotlib.collections": ("matplotlib", "plot")}


class MissingDependency(FingerbgError, ImportError):
    """An optional package that a feature needs is not installed."""


def require(module: str, feature: str):
    """The module, or a MissingDependency naming the feature, the package and the extra."""
    try:
        return importlib.import_module(module)
    except ImportError:
        package, extra = _EXTRAS[module]
        raise MissingDependency(f"{feature} needs {package}, which is not installed: pip install "
                                f"'fingerbg_compiler[{extra}]' (or pip install '{package}')") from None


# ------------------------------------------------------------------------------------ parameter sets

def grid(axes: Mapping | None = None, /, **more) -> dict[str, np.ndarray]:
    """Every combination of the values given per parameter, as a dict of arrays (one entry per
    run, the first parameter varying slowest): `grid(F_EDC=np.linspace(1, 8, 64), mu_hook=[0, 0.1])`
    is 128 runs.  Names that are not Python identifiers go in a dict: `grid({"spring.k": [1, 2]})`."""
    named = {**(dict(axes) if axes is not None else {}), **more}
    if not named:
        raise ArgumentError("grid() needs at least one parameter and its values, e.g. grid(k=[10, 20, 40])")
    columns = []
    for name, values in named.items():
        column = _numbers(f"grid: {name}", values)
        if column.ndim > 1 or column.size == 0:
            raise ArgumentError(f"grid: {name} must be a non-empty list of numbers, got {brief(values)}")
        columns.append(column.reshape(-1))
    mesh = np.meshgrid(*columns, indexing="ij")
    return {name: m.reshape(-1) for name, m in zip(named, mesh)}


def _numbers(what: str, values) -> np.ndarray:
    try:
        if isinstance(values, (str, bytes)):
            raise TypeError
        return np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentError(f"{what} must be numbers, got {brief(values)}") from None


@dataclass(frozen=True)
class ParamTable:
    """The parameters each run sets: `values[i, j]` is parameter `names[j]` of run i."""

    names: tuple
    values: np.ndarray

    def __len__(self) -> int:
        return self.values.shape[0]

    def run(self, i: int) -> dict:
        return dict(zip(self.names, self.values[i].tolist()))

    def rows(self, start: int, stop: int) -> ParamTable:
        return ParamTable(self.names, self.values[start:stop])


def param_table(model, param_sets) -> ParamTable:
    """`param_sets` (a dict of arrays, zipped; a list of dicts; a pandas DataFrame) as a table."""
    if hasattr(param_sets, "columns") and hasattr(param_sets, "to_numpy"):  # a DataFrame
        param_sets = {str(c): param_sets[c].to_numpy() for c in param_sets.columns}
    if isinstance(param_sets, Mapping):
        table = _zipped(param_sets)
    elif isinstance(param_sets, Sequence) and not isinstance(param_sets, (str, bytes)):
        table = _listed(model, param_sets)
    else:
        raise ArgumentError("param_sets must be a dict of arrays (zipped run by run), a list of dicts (one per "
                            f"run) or fb.grid(...), got {brief(param_sets)}")
    known = set(model.parameter_names)
    for name in table.names:
        if name not in known:
            raise ArgumentError(f"unknown parameter {name!r} in param_sets; the model's parameters are: "
                                f"{', '.join(model.parameter_names) or 'none'}")
    return table


def _zipped(columns: Mapping) -> ParamTable:
    if not columns:
        raise ArgumentError("param_sets is empty: give at least one parameter and its values")
    arrays = {}
    for name, values in columns.items():
        if not isinstance(name, str):
            raise ArgumentError(f"param_sets: parameter names are strings, got {brief(name)}")
        arrays[name] = _numbers(f"param_sets[{name!r}]", values)
        if arrays[name].ndim > 1:
            raise ArgumentError(f"param_sets[{name!r}] must hold one number per run, got an array of shape "
                                f"{arrays[name].shape}; give the entries of a vector parameter by name (rho[1], ...)")
    lengths = {name: a.size for name, a in arrays.items() if a.ndim == 1}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} has {n}" for name, n in lengths.items())
        raise ArgumentError(f"param_sets: the arrays are zipped run by run and must have one length, but {listed}; "
                            "fb.grid(...) gives every combination instead")
    runs = next(iter(lengths.values()), 1)
    if runs == 0:
        raise ArgumentError("param_sets holds no runs (its arrays are empty)")
    return ParamTable(tuple(arrays), np.column_stack([np.broadcast_to(a, (runs,)) for a in arrays.values()]))


def _listed(model, items: Sequence) -> ParamTable:
    if not len(items):
        raise ArgumentError("param_sets is empty: give at least one run")
    names, rows = None, []
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise ArgumentError(f"param_sets[{i}] must be a dict of parameter names to values, got {brief(item)}")
        scalar = model._scalar_parameters(dict(item))  # a vector parameter as its entries, as simulate() does
        if names is None:
            names = tuple(scalar)
        elif set(scalar) != set(names):
            raise ArgumentError(f"param_sets[{i}] sets {', '.join(sorted(scalar)) or 'nothing'} but param_sets[0] sets "
                                f"{', '.join(sorted(names)) or 'nothing'}; every run must set the same parameters")
        try:
            rows.append([float(scalar[n]) for n in names])
        except (TypeError, ValueError):
            bad = next(n for n in names if not _is_number(scalar[n]))
            raise ArgumentError(f"param_sets[{i}][{bad!r}] must be a number, got {brief(scalar[bad])}") from None
    return ParamTable(names, np.array(rows, dtype=float).reshape(len(items), len(names)))


def _is_number(value) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, (str, bytes))


# ------------------------------------------------------------------------------------ the plan

@dataclass(frozen=True)
class Plan:
    """What every run of an ensemble is given; `first` is the index of its first run (a batch is
    the plan of a slice of the runs)."""

    params: ParamTable
    initial: object  # None, one dict for every run, or a tuple of dicts, one per run
    kwargs: dict  # simulate()'s other arguments
    times: np.ndarray
    reduce: object  # None (the time series), "final", or a function of a Result
    batch: int  # the most runs of one batch
    first: int = 0
    workers: int = 1  # the threads or Dask workers that share the batches

    def __len__(self) -> int:
        return len(self.params)

    def initial_of(self, k: int):
        return self.initial[k] if isinstance(self.initial, tuple) else self.initial

    def batches(self):
        """The runs in batches that shrink as the runs left do ("guided" scheduling): each takes
        1/(2 x workers) of the runs left, at most `batch`.  Few batches, and the last ones of one
        run each, so that the workers finish together (with equal batches the last one alone
        kept one worker busy while the other had finished)."""
        start = 0
        while start < len(self):
            stop = start + min(self.batch, max(1, math.ceil((len(self) - start) / (2 * self.workers))))
            stop = min(stop, len(self))
            initial = self.initial[start:stop] if isinstance(self.initial, tuple) else self.initial
            yield replace(self, params=self.params.rows(start, stop), initial=initial, first=self.first + start)
            start = stop


_NOT_KWARGS = {"params": "give the parameters as param_sets (a scalar in a dict of arrays is used by every run)",
               "initial": "initial is an argument of simulate_many itself"}


_SOLVER_ARGUMENTS = ("rtol", "atol", "max_steps", "h_init", "h_max", "max_order", "linear_solver",
                     "max_events_per_interval", "delta_gamma_max", "lsetup_frequency",
                     "stability_limit_detection")  # simulate()'s, in the order solver_options takes them


def make_plan(model, param_sets, initial, reduce, kwargs: dict, workers: int, most: int,
              in_memory: bool = True) -> Plan:
    """Everything checked once, before any run (a mistake common to all runs is one error, not one
    per run), and how the runs go in batches (Plan.batches): at most `most` runs each (a batch
    stops at its next run after Ctrl-C, and the store's memory stays bounded)."""
    for name, hint in _NOT_KWARGS.items():
        if name in kwargs:
            raise ArgumentError(f"simulate_many: {name}= is not a simulate() argument here; {hint}")
    try:
        bound = inspect.signature(model.simulate).bind(**kwargs)
    except TypeError as exc:
        raise ArgumentError(f"simulate_many: {exc}") from None
    bound.apply_defaults()
    given = bound.arguments
    table = param_table(model, param_sets)
    times = time_grid(given["t_end"], given["dt"], given["t_eval"], given["t0"])
    model.solver_options(*(given[name] for name in _SOLVER_ARGUMENTS))
    if reduce is not None and not (isinstance(reduce, str) and reduce == "final") and not callable(reduce):
        raise ArgumentError(f"reduce must be \"final\" or a function of a Result, got {brief(reduce)}")
    plan = Plan(table, _initial_values(model, initial, len(table)), dict(kwargs), times, reduce, most, workers=workers)
    if reduce is None and in_memory:
        _check_block_size(model, plan, given["max_result_bytes"])
    return plan


def _initial_values(model, initial, runs: int):
    if initial is None or isinstance(initial, Mapping):
        model.apply_initial(np.zeros(len(model.state_names)), initial)  # (checks the names and values)
        return initial
    if not isinstance(initial, Sequence) or isinstance(initial, (str, bytes)) or len(initial) != runs:
        raise ArgumentError(f"initial must be a dict (for every run) or a list of {runs} dicts (one per run), "
                            f"got {brief(initial)}")
    for table in initial:
        model.apply_initial(np.zeros(len(model.state_names)), table)
    return tuple(initial)


# ------------------------------------------------------------------------------------ one batch of runs

class RemoteError(FingerbgError):
    """A run's error that could not travel back from a Dask worker as itself: its type and text."""

    def __init__(self, kind: str, message: str, t_reached: float | None = None) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind, self.message, self.t_reached = kind, message, t_reached

    def __reduce__(self):
        return RemoteError, (self.kind, self.message, self.t_reached)


def _portable(error: Exception) -> Exception:
    """`error` if it pickles and unpickles, else a RemoteError with its type and text."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001 (an exception class whose __init__ pickle cannot call again)
        return RemoteError(type(error).__name__, str(error), getattr(error, "t_reached", None))


@dataclass
class Batch:
    """What a batch of runs gives back: only arrays, and the errors and warnings of the runs that had some."""

    first: int
    data: np.ndarray | None  # (runs, times, variables), (runs, variables) for a reduce; None: no run succeeded
    status: np.ndarray
    stats: np.ndarray  # (runs, len(STAT_NAMES))
    errors: list = field(default_factory=list)  # (run, exception)
    warnings: list = field(default_factory=list)  # (run, [texts])
    names: tuple | None = None  # the variables of `data` when a reduce function named them


def run_batch(model, plan: Plan, cancel: threading.Event | None = None, portable: bool = False) -> Batch:
    """Run every run of `plan` (a thread's or a Dask worker's share), stopping early once `cancel`
    is set; the runs not started stay CANCELLED."""
    n = len(plan)
    names = None if callable(plan.reduce) else model.state_names + model.output_names
    batch = Batch(plan.first, None if names is None else _empty(plan, n, len(names)),
                  np.full(n, CANCELLED, dtype=np.int8), np.full((n, len(STAT_NAMES)), np.nan), names=names)
    for k in range(n):
        if cancel is not None and cancel.is_set():
            break
        try:
            result = model.simulate(params=plan.params.run(k), initial=plan.initial_of(k), progress=False,  # own bar
                                    **plan.kwargs)
            _keep(batch, k, result, plan.reduce, n)
            batch.status[k] = OK
        except Exception as error:  # noqa: BLE001 (a failed run is kept with its error; the others go on)
            partial = getattr(error, "result", None)
            if isinstance(partial, Result) and plan.reduce is None:
                _keep(batch, k, partial, None, n)  # the rows up to the failure
            if isinstance(partial, Result):
                error.result = None  # (its rows are in the block now; no per-run arrays are kept)
            batch.status[k] = FAILED
            batch.errors.append((plan.first + k, _portable(error) if portable else error))
    return batch


def _empty(plan: Plan, runs: int, width: int) -> np.ndarray:
    shape = (runs, width) if plan.reduce is not None else (runs, len(plan.times), width)
    return np.full(shape, np.nan)


def _keep(batch: Batch, k: int, result: Result, reduce, runs: int) -> None:
    """Run k's result into the batch's block (for a reduce: what it keeps of it)."""
    batch.stats[k] = [float(result.stats.get(name, np.nan)) for name in STAT_NAMES]
    if result.warnings or result.violations:
        batch.warnings.append((batch.first + k, list(result.warnings) + [str(v) for v in result.violations]))
    ns = len(result.state_names)
    if reduce is None:
        rows = len(result.t)
        batch.data[k, :rows, :ns], batch.data[k, :rows, ns:] = result.states, result.outputs
    elif reduce == "final":
        batch.data[k, :ns], batch.data[k, ns:] = result.states[-1], result.outputs[-1]
    else:
        kept = _reduced(reduce(result))
        if batch.names is None:
            batch.names, batch.data = tuple(kept), np.full((runs, len(kept)), np.nan)
        elif tuple(kept) != batch.names:
            raise ArgumentError(f"reduce returned {', '.join(kept)} for this run but {', '.join(batch.names)} for "
                                "another; it must return the same names for every run")
        batch.data[k] = list(kept.values())


def _reduced(kept) -> dict:
    if not isinstance(kept, Mapping) or not kept:
        raise ArgumentError(f"reduce must return a dict of names to numbers, got {brief(kept)}")
    values = {}
    for name, value in kept.items():
        if not isinstance(name, str) or not _is_number(value) or np.ndim(value):
            raise ArgumentError(f"reduce must return a dict of names to numbers, got {brief(name)}: {brief(value)}")
        values[name] = float(value)
    return values


# ------------------------------------------------------------------------------------ running them

def simulate_many(model, param_sets, *, initial=None, workers=None, client=None, progress=True, reduce=None,
                  store=None, **simulate_kwargs) -> Ensemble:
    """See `Model.simulate_many`."""
    if workers is not None:
        workers = whole_number("workers", workers, 1, 4096)
    if client is not None and workers is not None:
        raise ArgumentError("give workers (threads here) or client (Dask), not both")
    threads = workers or _cores()
    on_dask = _dask_threads(client) if client is not None else {}
    plan = make_plan(model, param_sets, initial, reduce, simulate_kwargs,
                     threads if client is None else max(1, sum(on_dask.values())), 64 if client is None else 1024,
                     store is None)
    sink = _Sink(model, plan, store)
    bar = _progress_bar(progress, len(plan))
    try:
        with warnings.catch_warnings():  # (each run's warnings are kept in ensemble.warnings; one summary below)
            warnings.simplefilter("ignore", SimulationWarning)
            warnings.simplefilter("ignore", InvariantWarning)
            if client is None:
                _run_threads(model, plan, threads, sink, bar)
            else:
                _run_dask(client, model, plan, on_dask, sink, bar)
    except KeyboardInterrupt:
        ensemble = sink.finish()
        raise Interrupted(f"interrupted: {int((ensemble.status == OK).sum())} of {len(plan)} runs finished, "
                          f"{int((ensemble.status == CANCELLED).sum())} cancelled (the finished runs are in "
                          ".result)", ensemble) from None
    finally:
        bar.close()
    ensemble = sink.finish()
    _summary_warning(ensemble)
    return ensemble


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _dask_threads(client) -> dict:
    """{address: threads} of the client's workers now ({} when the scheduler does not say)."""
    try:
        return {address: max(1, int(w.get("nthreads", 1)))
                for address, w in client.scheduler_info().get("workers", {}).items()}
    except Exception:  # noqa: BLE001 (a client without a scheduler answer: the batches go unaddressed)
        return {}


def _check_block_size(model, plan: Plan, limit: float) -> None:
    width = len(model.state_names) + len(model.output_names)
    size = len(plan) * len(plan.times) * width * 8
    if size > limit:
        raise ArgumentError(f"the ensemble's results would take {size / 2**30:.3g} GiB ({len(plan)} runs x "
                            f"{len(plan.times)} output times x {width} states and outputs x 8 bytes), more than "
                            f"max_result_bytes = {limit:.4g}; keep less of each run (reduce=\"final\" or a "
                            "function), write them to a store (store=\"out.zarr\"), or raise max_result_bytes")


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(progress: bool, total: int):
    if not progress:
        return _NoBar()
    try:
        tqdm = require("tqdm", "the progress bar of simulate_many").tqdm
    except MissingDependency as missing:
        warnings.warn(f"{missing}; simulate_many runs without it (progress=False hides this)", stacklevel=4)
        return _NoBar()
    return tqdm(total=total, unit="run", desc="simulate_many", leave=False)


def _run_threads(model, plan: Plan, threads: int, sink: _Sink, bar) -> None:
    """The batches on a thread pool, at most two per thread in flight (the store's memory stays
    bounded).  On Ctrl-C the batches not started are cancelled, the running ones stop after their
    current run, and every batch that ran is kept: each hands its result to `deliveries` itself,
    so that none is lost wherever in this loop (or in the pool's own code) the KeyboardInterrupt lands."""
    cancel, deliveries = threading.Event(), _Deliveries()
    batches = plan.batches()
    running: set = set()
    pool = ThreadPoolExecutor(threads, thread_name_prefix="fingerbg")
    try:
        while True:
            for part in batches:
                running.add(pool.submit(deliveries.run, model, part, cancel))
                if len(running) >= 2 * threads:
                    break
            if not running:
                return
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                _collect(sink, bar, future.result())
                running.discard(future)
    except BaseException:
        cancel.set()
        pool.shutdown(wait=False, cancel_futures=True)
        for batch in deliveries.drained():
            sink.add(batch)
        raise
    finally:
        pool.shutdown(wait=True)


class _Deliveries:
    """The batches the pool's threads ran, and how many run now.  Once `cancel` is set, a batch
    that starts runs nothing, so when none runs every run that was made is here."""

    def __init__(self) -> None:
        self.done, self.running, self.changed = [], 0, threading.Condition()

    def run(self, model, plan: Plan, cancel: threading.Event) -> Batch:
        with self.changed:
            self.running += 1
        try:
            batch = run_batch(model, plan, cancel)
            self.done.append(batch)
            return batch
        finally:
            with self.changed:
                self.running -= 1
                self.changed.notify_all()

    def drained(self) -> list:
        with self.changed:
            self.changed.wait_for(lambda: self.running == 0)
        return list(self.done)


def _collect(sink: _Sink, bar, batch: Batch) -> None:
    sink.add(batch)
    bar.update(len(batch.status))


# Dask settings for a cluster that runs sweeps of C calls, for `dask.config.set(DASK_SETTINGS)` around
# the creation of a LocalCluster (its worker and nanny processes take the configuration they were
# started with), or the same keys in a worker's YAML or environment (DASK_DISTRIBUTED__WORKER__
# PROFILE__ENABLED=False, ...).  Each costs CPU on a clock, not per task: on 2 cores with a 2-worker
# LocalCluster running 4 s of GIL-free tasks, the cluster's own threads took 0.93 CPU s with Dask's
# defaults (client and scheduler 0.18, the two workers' event loops 0.38, the two nannies 0.37;
# 12 % of the machine) and 0.24 s with these: the statistical profiler samples the running
# task's stack 100 times a second, the event-loop health check runs every 20 ms, the system monitor
# (psutil, for the dashboard) every 500 ms and the nanny's and worker's memory checks every 100 ms.
# What is lost: the dashboard's profile page, finer system plots, and a memory limit noticed within
# 1 s instead of 0.1 s.  The scheduler's active memory manager is off too: it drops every copy of
# the model but one between two simulate_many calls, so that at the start of each call a worker
# first fetched the model from the other (0.08 to 0.2 s late, loaded); without it the copies that
# are no longer needed stay on the workers.
DASK_SETTINGS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "500ms",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.scheduler.active-memory-manager.start": False,
}


# model -> {client id: the future of the model on that client's workers}: the model goes to the
# workers once, not once per simulate_many (pickling and loading it there cost the planar finger
# ~0.1 s a call); the entry goes with the model, and with it the copies on the workers.
_SHIPPED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _shipped(client, model):
    """The model on the workers of `client` (scattered to every worker once, again if they lost it)."""
    remote = _SHIPPED.get(model, {}).get(client.id)
    if remote is not None and remote.status == "finished" and remote.client is client:
        return remote
    try:
        remote = client.scatter(model, broadcast=True, hash=False)
    except Exception as exc:  # noqa: BLE001 (how a worker process fails to receive the model varies)
        raise FingerbgError(f"the model could not be sent to the Dask workers ({type(exc).__name__}: "
                            f"{str(exc)[:300]}); workers in other processes need a Model that pickles") from None
    live = {cid: f for cid, f in _SHIPPED.get(model, {}).items() if f.client.status == "running"}
    _SHIPPED[model] = {**live, client.id: remote}
    return remote


def _run_dask(client, model, plan: Plan, threads: dict, sink: _Sink, bar) -> None:
    """The batches as Dask tasks, the model sent once to every worker (scatter, broadcast), fed
    from here: each worker thread has one batch running and one waiting, and when a batch comes
    back the next one (sized then, Plan.batches) goes to the worker that ran it.  Submitted all
    at once, the scheduler gave each one-thread worker two batches, and at the tail one worker
    idled (2.2 s of 30 on a loaded machine) while a large batch waited behind another on the
    other worker until work stealing moved it.  `threads`: {worker address: threads}, the
    workers known at the start ({}: every batch submitted at once, to whichever worker)."""
    distributed = require("dask.distributed", "simulate_many(client=...)")
    remote = _shipped(client, model)
    batches, sent, finished = plan.batches(), {}, distributed.as_completed()

    def send(worker) -> None:
        part = next(batches, None)
        if part is not None:  # (allow_other_workers: a worker that leaves does not strand its batches)
            where = {} if worker is None else {"workers": [worker], "allow_other_workers": True}
            future = client.submit(run_batch, remote, part, None, True, pure=False, **where)
            sent[future] = worker
            finished.add(future)

    try:
        for _ in range(2):  # (in turn: each worker's first batch is among the large ones)
            for worker, n in threads.items():
                for _ in range(n):
                    send(worker)
        if not threads:
            for _ in range(len(plan)):
                send(None)
        for future in finished:
            send(sent[future])  # (before fetching this one's results: the worker's queue refilled first)
            _collect(sink, bar, future.result())
            del sent[future]  # (after: a Ctrl-C meanwhile still finds it below)
    except BaseException:
        done = [f for f in sent if f.status == "finished"]
        client.cancel([f for f in sent if f.status != "finished"])
        for future in done:
            sink.add(future.result())
        raise


def _summary_warning(ensemble: Ensemble) -> None:
    notes = []
    if ensemble.errors:
        first = ensemble.errors[0]
        notes.append(f"{len(ensemble.errors)} of {len(ensemble)} runs failed (ensemble.errors); the first, run "
                     f"{first.run} ({_params_text(first.params)}): {first.error}")
    if ensemble.warnings:
        notes.append(f"{len(ensemble.warnings)} runs have solver warnings (ensemble.warnings)")
    if notes:
        warnings.warn("; ".join(notes), SimulationWarning, stacklevel=4)


def _params_text(params: dict) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in params.items()) or "the defaults"


# ------------------------------------------------------------------------------------ collecting them

@dataclass(frozen=True)
class RunError:
    """A run that failed: its index, the parameters it set, and its error."""

    run: int
    params: dict
    error: Exception


class _Sink:
    """Where the batches land: one block in memory, or a Zarr store written in run order."""

    def __init__(self, model, plan: Plan, store) -> None:
        self.model, self.plan, self.store = model, plan, store
        n = len(plan)
        self.names = None if callable(plan.reduce) else model.state_names + model.output_names
        self.data = _empty(plan, n, len(self.names)) if self.names is not None and store is None else None
        self.status = np.full(n, CANCELLED, dtype=np.int8)
        self.stats = np.full((n, len(STAT_NAMES)), np.nan)
        self.errors, self.warnings, self.added = {}, {}, set()
        self.writer = _StoreWriter(store, self) if store is not None else None

    def add(self, batch: Batch) -> None:
        """(Adding a batch again changes nothing: after Ctrl-C the runners add what they have.)"""
        if batch.first in self.added:
            return
        rows = slice(batch.first, batch.first + len(batch.status))
        if batch.names is not None and self.names is None:
            self.names = batch.names
            if self.writer is None:
                self.data = np.full((len(self.plan), len(batch.names)), np.nan)
        if batch.data is not None and batch.names != self.names:  # a reduce that named other things elsewhere
            error = ArgumentError(f"reduce returned {', '.join(batch.names)} in some runs but {', '.join(self.names)} "
                                  "in others; it must return the same names for every run")
            batch.errors += [(batch.first + k, error) for k in np.flatnonzero(batch.status == OK)]
            batch.status[batch.status == OK], batch.data = FAILED, None
        self.status[rows], self.stats[rows] = batch.status, batch.stats
        self.errors.update({run: RunError(run, self.plan.params.run(run), error) for run, error in batch.errors})
        self.warnings.update(batch.warnings)
        if self.writer is not None:
            self.writer.add(batch)
        elif batch.data is not None:
            self.data[rows] = batch.data
        self.added.add(batch.first)

    def finish(self) -> Ensemble:
        if self.writer is not None:
            self.writer.finish()
        states = self.model.state_names if self.plan.reduce is None else ()
        return Ensemble(self.names or (), states, self.plan.times if self.plan.reduce is None else None, self.data,
                        self.plan.params, self.status, dict(zip(STAT_NAMES, self.stats.T)),
                        [self.errors[run] for run in sorted(self.errors)],
                        dict(sorted(self.warnings.items())), _settings(self.plan.kwargs),
                        Path(self.store) if self.store is not None else None, self.model.units)


def _settings(kwargs: dict) -> dict:
    """simulate()'s arguments that the Dataset keeps as attributes (numbers and strings)."""
    return {k: v for k, v in kwargs.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}


class _StoreWriter:
    """The batches appended to a Zarr store (format 2) in run order; a batch that arrives early
    waits for the ones before it."""

    def __init__(self, path, sink: _Sink) -> None:
        self.xr = require("xarray", "simulate_many(store=...)")
        require("zarr", "simulate_many(store=...)")
        self.path, self.sink = Path(path), sink
        self.next, self.waiting, self.written = 0, {}, False

    def add(self, batch: Batch) -> None:
        if batch.first < self.next:  # (written already)
            return
        self.waiting[batch.first] = batch
        while self.next in self.waiting and self.sink.names is not None:  # (a reduce names its variables)
            self._write(self.waiting.pop(self.next))

    def finish(self) -> None:
        """Write what waits, the runs never run as cancelled, and the totals as attributes."""
        for part in self.sink.plan.batches():
            if part.first >= self.next:
                self._write(self.waiting.pop(part.first, None) or Batch(part.first, None, np.full(len(part), CANCELLED,
                            dtype=np.int8), np.full((len(part), len(STAT_NAMES)), np.nan)))
        attrs = {**_settings(self.sink.plan.kwargs), **_totals(self.sink.status, dict(zip(STAT_NAMES, self.sink.stats.T)))}
        self.xr.Dataset(attrs=attrs).to_zarr(self.path, mode="a", zarr_format=2)  # (the group's attributes)

    def _write(self, batch: Batch) -> None:
        plan, names, n = self.sink.plan, self.sink.names or (), len(batch.status)
        data = batch.data if batch.data is not None else _empty(plan, n, len(names))
        rows = slice(batch.first, batch.first + n)
        ds = _dataset(self.xr, names, plan.times if plan.reduce is None else None, data,
                      plan.params.rows(rows.start, rows.stop), batch.status, np.arange(rows.start, rows.stop),
                      _settings(plan.kwargs), self.sink.model.units)
        if self.written:
            ds.to_zarr(self.path, append_dim="run", zarr_format=2)
        else:
            ds.to_zarr(self.path, mode="w", zarr_format=2)
        self.written, self.next = True, rows.stop


def _totals(status: np.ndarray, stats: dict) -> dict:
    counts = {f"n_{name}": int((status == code).sum()) for code, name in enumerate(STATUS)}
    sums = {name: (float if name == "time_total" else int)(np.nansum(values)) for name, values in stats.items()}
    return {"n_runs": int(status.size), **counts, **sums}


def _dataset(xr, names, times, data, params: ParamTable, status, runs, attrs: dict, units: Mapping):
    """The Dataset of a block of runs: dims (run, time) (only run for a reduce); a variable or
    swept parameter the model gives a unit has it as attrs["units"], as CF and xarray expect."""
    clash = [n for n in names if n in COORDINATES or n in params.names]
    if clash:
        raise FingerbgError(f"the model's variable {clash[0]!r} has the name of a coordinate of the Dataset "
                            f"({', '.join(COORDINATES + params.names)})")
    coords = {"run": runs, "status": ("run", np.array(STATUS, dtype=str)[status])}
    coords.update({name: ("run", params.values[:, j], _unit_attrs(units, name)) for j, name in enumerate(params.names)})
    dims = ("run",)
    if times is not None:
        coords["time"], dims = times, ("run", "time")
    variables = {name: (dims, data[..., j], _unit_attrs(units, name)) for j, name in enumerate(names)}
    return xr.Dataset(variables, coords, attrs)


def _unit_attrs(units: Mapping, name: str) -> dict:
    return {"units": units[name]} if name in units else {}


def labelled(name: str, units: Mapping) -> str:
    """`name [unit]` for a plot's label, or the name alone when it has no unit."""
    return f"{name} [{units[name]}]" if name in units else name


# ------------------------------------------------------------------------------------ the ensemble

@dataclass(eq=False)  # (an ensemble is compared by its arrays, not with ==)
class Ensemble:
    """The runs of `simulate_many`: `data[run, time, variable]` (without time after a reduce),
    the parameters each run set (`params`), `status` per run (0 ok, 1 failed, 2 cancelled, as in
    STATUS), the numbers of each run's `stats`, the `errors` of the failed runs and the
    `warnings` of the runs that had some.  With a store, `data` is None: it is read from `store`."""

    names: tuple
    state_names: tuple  # the first of `names` (the rest are outputs); none after a reduce
    times: np.ndarray | None
    data: np.ndarray | None
    params: ParamTable
    status: np.ndarray
    stats: dict
    errors: list
    warnings: dict
    settings: dict = field(default_factory=dict)
    store: Path | None = None
    units: dict = field(default_factory=dict)  # {name: unit} of the model's states, parameters and outputs

    def __len__(self) -> int:
        return self.status.size

    def __getitem__(self, name: str) -> np.ndarray:
        """A variable of every run: (runs, times), or (runs,) after a reduce."""
        if name in self.params.names:
            return self.params.values[:, self.params.names.index(name)]
        if name not in self.names:
            raise KeyError(f"no variable named {name!r}; have {', '.join(self.params.names + self.names)}")
        if self.data is None:
            return self.to_xarray()[name].values
        return self.data[..., self.names.index(name)]

    @property
    def ok(self) -> np.ndarray:
        """True for each run that finished."""
        return self.status == OK

    def result(self, run: int) -> Result:
        """Run `run` as a Result (its arrays are views into the block; NaN after a failure)."""
        if self.times is None:
            raise ArgumentError("a reduced ensemble keeps no time series; result() needs simulate_many without reduce")
        block = self.data[run] if self.data is not None else np.stack(
            [self.to_xarray()[n].values[run] for n in self.names], axis=-1)
        ns = len(self.state_names)
        return Result(self.times, self.names[:ns], self.names[ns:], block[:, :ns], block[:, ns:],
                      {k: v[run] for k, v in self.stats.items()}, self.params.run(run), self.warnings.get(run, []),
                      units={n: self.units[n] for n in self.names if n in self.units})

    def to_xarray(self):
        """A Dataset: dims run x time, the swept parameters and the status as coordinates on run, the
        states and outputs as variables, the runs' counts and summed solver stats as attributes."""
        xr = require("xarray", "Ensemble.to_xarray()")
        if self.store is not None:
            return xr.open_zarr(self.store, zarr_format=2)
        attrs = {**_settings(self.settings), **_totals(self.status, self.stats)}
        return _dataset(xr, self.names, self.times, self.data, self.params, self.status, np.arange(len(self)), attrs,
                        self.units)

    def to_pandas(self):
        """Long format: one row per run and output time, columns run, time, status, the swept
        parameters, then the states and outputs."""
        require("pandas", "Ensemble.to_pandas()")
        table = self.to_xarray().to_dataframe().reset_index()
        first = [c for c in ("run", "time", "status") + self.params.names if c in table.columns]
        return table[first + [c for c in table.columns if c not in first]]

    def final(self) -> Ensemble:
        """The last values of each run, as an Ensemble without time (NaN for a run that failed)."""
        if self.times is None:
            return self
        if self.data is None:
            ds = self.to_xarray().isel(time=-1)
            last = np.stack([ds[n].values for n in self.names], axis=-1)
        else:
            last = self.data[:, -1, :].copy()
        return replace(self, times=None, data=last, store=None, state_names=())

    def plot(self, name: str, hue: str | None = None, ax=None):
        """`name` against time, one line per finished run coloured by the swept parameter `hue`;
        after a reduce (or final()), `name` against `hue` (default: the first swept parameter)."""
        return plot_ensemble(self, name, hue, ax)

    def __repr__(self) -> str:
        return ensemble_summary(self)


def _plot_across(ensemble: Ensemble, values: np.ndarray, ok: np.ndarray, across: str | None, ax) -> None:
    """Values against the swept parameter `across`: one line per combination of the other swept parameters."""
    x = ensemble[across] if across else np.arange(len(ensemble))
    others = [j for j, n in enumerate(ensemble.params.names) if n != across]
    groups, which = np.unique(ensemble.params.values[:, others], axis=0, return_inverse=True)
    for g, combination in enumerate(groups):
        rows = np.flatnonzero(ok & (which.reshape(-1) == g))
        rows = rows[np.argsort(x[rows], kind="stable")]
        label = ", ".join(f"{ensemble.params.names[j]} = {v:.4g}" for j, v in zip(others, combination)) or None
        ax.plot(x[rows], values[rows], "o-", label=label)
    if len(groups) > 1:
        ax.legend()
    ax.set_xlabel(labelled(across, ensemble.units) if across else "run")


def plot_ensemble(ensemble: Ensemble, name: str, hue: str | None, ax):
    plt = require("matplotlib.pyplot", "Ensemble.plot()")
    if hue is not None and hue not in ensemble.params.names:
        raise ArgumentError(f"hue must be a swept parameter ({', '.join(ensemble.params.names) or 'none'}), got {hue!r}")
    values, ok = ensemble[name], ensemble.ok
    ax = ax if ax is not None else plt.subplots()[1]
    if ensemble.times is None:
        _plot_across(ensemble, values, ok, hue or (ensemble.params.names[0] if ensemble.params.names else None), ax)
    else:
        collections = require("matplotlib.collections", "Ensemble.plot()")
        lines = collections.LineCollection([np.column_stack([ensemble.times, v]) for v in values[ok]], linewidths=1)
        if hue is not None:
            lines.set_array(ensemble[hue][ok])
            lines.set_cmap("viridis")
            ax.figure.colorbar(lines, ax=ax, label=labelled(hue, ensemble.units))
        ax.add_collection(lines)
        ax.autoscale_view()
        ax.set_xlabel("time")
    ax.set_ylabel(labelled(name, ensemble.units))
    return ax


# ------------------------------------------------------------------------------------ summaries

def _listing(names, shown: int = 8) -> str:
    names = list(names)
    more = f", ... ({len(names) - shown} more)" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


def ensemble_summary(ensemble: Ensemble) -> str:
    counts = ", ".join(f"{int((ensemble.status == code).sum())} {word}" for code, word in enumerate(STATUS))
    shape = (f"{len(ensemble.times)} output times, t = {ensemble.times[0]:.6g} .. {ensemble.times[-1]:.6g}"
             if ensemble.times is not None else "reduced (no time)")
    swept = ", ".join(f"{n} ({np.nanmin(c):.4g} .. {np.nanmax(c):.4g})"
                      for n, c in zip(ensemble.params.names, ensemble.params.values.T)) or "none"
    lines = [f"Ensemble: {len(ensemble)} runs ({counts}), {shape}",
             f"  swept: {swept}",
             f"  {len(ensemble.names)} variables: {_listing(ensemble.names)}"]
    if ensemble.store is not None:
        lines.append(f"  stored in {ensemble.store}")
    if ensemble.errors:
        lines.append(f"  first error: run {ensemble.errors[0].run}: {str(ensemble.errors[0].error)[:200]}")
    return "\n".join(lines)


def _stats_text(stats: dict) -> str:
    parts = [f"{stats[k]} {label}" for k, label in (("steps", "steps"), ("rhs_evals", "rhs evaluations"),
                                                     ("jac_evals", "Jacobians")) if k in stats]
    if "linear_solver" in stats:
        parts.append(f"{stats['linear_solver']} linear solver")
    if stats.get("time_total"):
        parts.append(f"{stats['time_total'] * 1e3:.3g} ms in C")
    return ", ".join(parts) or "none"


def result_summary(result: Result) -> str:
    """What `repr(result)` shows: sizes, names, solver stats and counts, never the arrays."""
    t = result.t
    span = f"t = {t[0]:.6g} .. {t[-1]:.6g}" if len(t) else "no output times"
    events = result.stats.get("n_events", len(result.events))
    return "\n".join([
        f"Result: {len(t)} output times, {span}",
        f"  {len(result.state_names)} states: {_listing(result.state_names)}",
        f"  {len(result.output_names)} outputs: {_listing(result.output_names)}",
        f"  stats: {_stats_text(result.stats)}",
        f"  {events} switching events, {len(result.warnings)} warnings, {len(result.violations)} invariant violations"])


def _html_table(title: str, header: tuple, rows: list, open_below: int = 20, shown: int = 1000) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows[:shown])
    if len(rows) > shown:
        body += f"<tr><td colspan={len(header)}>... {len(rows) - shown} more</td></tr>"
    state = " open" if len(rows) <= open_below else ""
    return (f"<details{state}><summary>{html.escape(title)} ({len(rows)})</summary>"
            f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></details>")


def result_html(result: Result) -> str:
    t = result.t
    span = f"t = {t[0]:.6g} .. {t[-1]:.6g}" if len(t) else "no output times"
    final = result.states[-1] if len(t) else [math.nan] * len(result.state_names)
    final_out = result.outputs[-1] if len(t) else [math.nan] * len(result.output_names)
    items = [(k, v) for k, v in result.stats.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)]
    return (f"<div><b>Result</b>: {len(t)} output times, {html.escape(span)}; "
            f"{result.stats.get('n_events', len(result.events))} switching events, {len(result.warnings)} warnings, "
            f"{len(result.violations)} invariant violations"
            + _html_table("states", ("name", "final value", "unit"),
                          [(n, f"{v:.6g}", result.units.get(n, "")) for n, v in zip(result.state_names, final)])
            + _html_table("outputs", ("name", "final value", "unit"),
                          [(n, f"{v:.6g}", result.units.get(n, "")) for n, v in zip(result.output_names, final_out)])
            + _html_table("solver stats", ("stat", "value"), items, open_below=0)
            + "</div>")


def model_html(model) -> str:
    """The state, parameter and output tables of a model (the initial values at the defaults)."""
    defaults = model.parameter_vector(None)
    try:
        initial = model.initial_state(defaults)
    except Exception:  # noqa: BLE001 (a display must not fail: the initial values are then left out)
        initial = [math.nan] * len(model.state_names)
    name = html.escape(str(model._origin[1])) if getattr(model, "_origin", None) else "model"
    return (f"<div><b>Model</b> {name}: {len(model.state_names)} states, {len(model.parameter_names)} parameters, "
            f"{len(model.output_names)} outputs"
            + _html_table("states", ("name", "initial value (defaults)", "unit"),
                          [(n, f"{v:.6g}", model.units.get(n, "")) for n, v in zip(model.state_names, initial)])
            + _html_table("parameters", ("name", "default", "unit"),
                          [(n, f"{v:.6g}", model.units.get(n, "")) for n, v in zip(model.parameter_names, defaults)])
            + _html_table("outputs", ("name", "unit"), [(n, model.units.get(n, "")) for n in model.output_names])
            + "</div>")


# ------------------------------------------------------------------------------------ one Result

def result_to_xarray(result: Result):
    """A Dataset with dim time, one variable per state and output, the solver's numbers and texts
    as attributes (not the events)."""
    xr = require("xarray", "Result.to_xarray()")
    attrs = {k: v for k, v in result.stats.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)}
    variables = {n: ("time", result[n], _unit_attrs(result.units, n)) for n in result.names}
    return xr.Dataset(variables, {"time": result.t}, attrs)


def result_to_pandas(result: Result):
    """A DataFrame indexed by time, one column per state and output."""
    pd = require("pandas", "Result.to_pandas()")
    table = np.column_stack([result.states, result.outputs])
    return pd.DataFrame(table, index=pd.Index(result.t, name="time"), columns=list(result.names))


MAX_PLOTTED = 12  # result.plot() without names plots the outputs when there are at most this many


def plot_result(result: Result, names, ax=None, units: Mapping | None = None):
    """`names` (default: the outputs, or the states of a model without outputs) against time; a
    vector or matrix name plots its entries.  The labels carry the model's units (result.units),
    `units` adding or replacing some (`{"t": "s"}`: the model gives time none)."""
    plt = require("matplotlib.pyplot", "Result.plot()")
    if not names:
        names = result.output_names or result.state_names
        if len(names) > MAX_PLOTTED:
            raise ArgumentError(f"the result has {len(names)} outputs; name the ones to plot, e.g. "
                                f"result.plot({names[0]!r}, {names[1]!r})")
    units = {**result.units, **_vector_units(result, names), **(units or {})}
    ax = ax if ax is not None else plt.subplots()[1]
    for name in names:
        series = result[name]  # (a KeyError names the variables there are)
        label = labelled(name, units)
        if series.ndim == 1:
            ax.plot(result.t, series, label=label)
        else:
            for k, column in enumerate(series.reshape(len(result.t), -1).T):
                ax.plot(result.t, column, label=f"{label}[{k + 1}]")
    ax.set_xlabel(labelled("t", units))
    if len(names) == 1 and result[names[0]].ndim == 1:
        ax.set_ylabel(labelled(names[0], units))
    else:
        ax.legend()
    return ax


def _vector_units(result: Result, names) -> dict:
    """The unit of a vector or matrix name (`r` for r[1], r[2], r[3]) when its entries share one."""
    out = {}
    for name in names:
        entries = None if name in result.state_names + result.output_names else vector_entries(name, result.names)
        if entries:
            found = {result.units.get(n) for n in entries[1]}
            if len(found) == 1 and None not in found:
                out[name] = found.pop()
    return out
