"""What every simulator of a model shares: arguments, parameter values, results.

The compiled C path (`model.Model`) and the pure-Python reference
(`reference.ReferenceModel`) differ only in `_integrate`; everything a user
passes in is checked here once, with errors that name the offending argument.
"""
from __future__ import annotations

import csv
import math
import operator
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
from numpy.typing import ArrayLike

from .errors import FingerbgError, SimulationError
from .progress import checked_progress


class ArgumentError(FingerbgError, ValueError):
    """A bad argument to simulate(): unknown name, NaN value, bad time grid."""


@dataclass(frozen=True)
class SolverOptions:
    """The integrator's settings of one `simulate` call, checked (`Simulator.solver_options`)."""

    rtol: float
    atol: np.ndarray  # one value or one per state
    max_steps: int
    h_init: float
    h_max: float
    max_order: int
    linear_solver: str  # one of LINEAR_SOLVERS
    max_events_per_interval: int = 10_000  # more switching events between two output times: FBG_ERR_CHATTER
    # How often CVODE sets its Newton matrix up again, and BDF's stability-limit detection (0 and
    # None: CVODE's defaults, 0.3, 20 and off; docs/design.md, "Solver settings").  The Python
    # reference (scikits.odes) has no such settings and runs with CVODE's defaults.
    delta_gamma_max: float = 0.0
    lsetup_frequency: int = 0
    stability_limit_detection: bool | None = None
    # Invariant-driven refinement: an output interval whose drift of a `constant` invariant overspends
    # its share of the tolerance is integrated again at tolerances 10x tighter, up to this many times
    # (0: off; csrc/fbg_runtime.c, "Invariant-driven refinement").  The compiled model only.
    max_refinements: int = 0


class SimulationWarning(UserWarning):
    """A simulation finished, but something in it may not be what was asked for (`result.warnings`)."""


# In the order of the runtime's FBG_LINSOL_* codes.  "auto": chosen in C by size, density and
# bandwidth of the analytic Jacobian (choose_linear_solver in csrc/fbg_runtime.c); "dense-fd":
# dense with CVODE's difference-quotient Jacobian; "dense", "klu" (sparse) and "band" use the
# analytic Jacobian, "band" with the half-bandwidths of its sparsity pattern; "lu": the model's
# generated sparse LU (sparselu.py), with KLU for a matrix whose static pivots fail.
LINEAR_SOLVERS = ("auto", "dense-fd", "dense", "klu", "band", "lu")


SENSITIVITY_METHODS = ("staggered", "simultaneous")  # in the order of FBG_SENS_*


@dataclass(frozen=True)
class SensitivityRequest:
    """What `simulate(sensitivities=...)` asks of the integrator, checked: for each named parameter
    theta_k its direction dp/dtheta_k in parameter space (total: the defaults that read theta_k
    follow it), its magnitude (the scale of its sensitivities' tolerances), and the states whose
    initial value was given (their initial sensitivity is 0)."""

    names: tuple[str, ...]
    directions: np.ndarray  # (n_sens, n_params)
    scale: np.ndarray  # (n_sens,)
    held_initial: tuple[int, ...]
    method: str  # one of SENSITIVITY_METHODS
    error_control: bool


@dataclass(frozen=True)
class Event:
    """A switching event: surface `surface` crossed zero at time `t` (direction +1 rising, -1 falling)."""

    t: float
    surface: int
    direction: int
    description: str


class InvariantWarning(UserWarning):
    """An invariant of the model was violated at some output times (result.violations)."""


@dataclass(frozen=True)
class Violation:
    """An invariant that did not hold: at `rows` output times, first at `t_first`; at `t_worst` it
    exceeded its limit by `excess` (for constant(): |value - first value| - tolerance)."""

    invariant: str
    where: str  # file:line of the declaration
    rows: int
    t_first: float
    t_worst: float
    excess: float

    def __str__(self) -> str:
        return (f"{self.where}: invariant '{self.invariant}' violated at {self.rows} output time"
                f"{'s' if self.rows != 1 else ''}, first at t = {self.t_first:.9g}; worst at t = "
                f"{self.t_worst:.9g}, by {self.excess:.3g} beyond its limit")


class InvariantError(SimulationError):
    """simulate(strict=True) and an invariant was violated; `.result` holds the whole run."""

    def __init__(self, violations, result) -> None:
        self.violations = violations
        super().__init__("; ".join(str(v) for v in violations), 0, "FBG_INVARIANT", float(result.t[-1]), result)


@dataclass
class Result:
    """Time series of one simulation: `result.t`, `result["spring.q"]`, `result.stats`."""

    t: np.ndarray
    state_names: tuple[str, ...]
    output_names: tuple[str, ...]
    states: np.ndarray  # (len(t), n_states)
    outputs: np.ndarray  # (len(t), n_outputs)
    stats: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)  # texts, also issued as SimulationWarning
    violations: list = field(default_factory=list)  # Violation, one per invariant that did not hold
    # simulate(sensitivities=[...]): the parameters, and d(state)/d(parameter), d(output)/d(parameter)
    # at the output times, shaped (len(t), n_sens, n_states) and (len(t), n_sens, n_outputs)
    sensitivity_parameters: tuple = ()
    state_sensitivities: np.ndarray | None = None
    output_sensitivities: np.ndarray | None = None
    # {name: unit} of the states and outputs the model gives a unit (shared by a model's results)
    units: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        """A series by name; a vector or matrix of the model (`r` for r[1], r[2], r[3]) as an array
        of shape (len(t), n) or (len(t), rows, columns)."""
        if name == "t":
            return self.t
        if name in self.state_names:
            return self.states[:, self.state_names.index(name)]
        if name in self.output_names:
            return self.outputs[:, self.output_names.index(name)]
        entries = vector_entries(name, self.names)
        if entries:
            shape, names = entries
            return np.stack([self[n] for n in names], axis=-1).reshape((len(self.t),) + shape)
        raise KeyError(f"no state or output named {name!r}; have {', '.join(self.names)}")

    def sensitivity(self, name: str, param: str) -> np.ndarray:
        """d name / d param at the output times: `name` a state or output (a vector or matrix of the
        model as for `result[name]`), `param` one of the parameters of `simulate(sensitivities=...)`.
        The derivative is total: a parameter whose default reads `param` follows it."""
        if param not in self.sensitivity_parameters:
            have = ", ".join(self.sensitivity_parameters) or "none (simulate(..., sensitivities=[...]) computes them)"
            raise KeyError(f"no sensitivities with respect to {param!r}; this result has them for: {have}")
        k = self.sensitivity_parameters.index(param)
        if name in self.state_names:
            return self.state_sensitivities[:, k, self.state_names.index(name)]
        if name in self.output_names:
            return self.output_sensitivities[:, k, self.output_names.index(name)]
        entries = vector_entries(name, self.names)
        if entries:
            shape, names = entries
            return np.stack([self.sensitivity(n, param) for n in names], axis=-1).reshape((len(self.t),) + shape)
        raise KeyError(f"no state or output named {name!r}; have {', '.join(self.names)}")

    def __contains__(self, name: str) -> bool:
        return (name == "t" or name in self.state_names or name in self.output_names
                or vector_entries(name, self.names) is not None)

    @property
    def events(self) -> list[Event]:
        """Switching events in time order (exact switching only)."""
        return self.stats.get("events", [])

    @property
    def events_truncated(self) -> bool:
        """True when there were more events than `events` keeps (all are counted in stats["n_events"])."""
        return self.stats.get("n_events", 0) > len(self.events)

    @property
    def names(self) -> tuple[str, ...]:
        """The states' and the outputs' names, in the order of the columns."""
        return self.state_names + self.output_names

    def as_dict(self) -> dict[str, np.ndarray]:
        """`{"t": times, name: values, ...}` for every state and output."""
        return {"t": self.t, **{n: self[n] for n in self.names}}

    def to_xarray(self):
        """An xarray Dataset: dim time, one variable per state and output, the stats as attributes."""
        from .ensemble import result_to_xarray
        return result_to_xarray(self)

    def to_pandas(self):
        """A pandas DataFrame indexed by time, one column per state and output."""
        from .ensemble import result_to_pandas
        return result_to_pandas(self)

    def plot(self, *names: str, ax=None, units=None):
        """The named series against time with matplotlib (default: the outputs), labelled with the
        model's units (`units` adds or replaces some: {"t": "s"}); returns the Axes."""
        from .ensemble import plot_result
        return plot_result(self, names, ax, units)

    def __repr__(self) -> str:
        from .ensemble import result_summary
        return result_summary(self)

    def _repr_html_(self) -> str:
        from .ensemble import result_html
        return result_html(self)

    def __getstate__(self) -> dict:
        """The fields, those made on first read made now (what a run left for them is not pickled)."""
        for name in _MADE_WHEN_READ:
            getattr(self, name)
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_run_")}

    @classmethod
    def _of_run(cls, t: np.ndarray, state_names: tuple, output_names: tuple, states: np.ndarray,
               outputs: np.ndarray, stats, parameter_values: tuple, warnings: list, units: dict) -> "Result":
        """The Result of a run, without the dicts nobody may read: `stats` a dict, or an object whose
        `as_dict()` makes it when `result.stats` is first read; `parameter_values` (names, vector)
        for `result.parameters`.  (The dataclass's __init__, with its default factories, costs a
        short simulate() more than all its other Python.)"""
        result = cls.__new__(cls)
        fields = {"t": t, "state_names": state_names, "output_names": output_names, "states": states,
                  "outputs": outputs, "warnings": warnings, "violations": [], "sensitivity_parameters": (),
                  "state_sensitivities": None, "output_sensitivities": None, "units": units,
                  "_run_parameters": parameter_values}
        fields["stats" if type(stats) is dict else "_run_stats"] = stats
        result.__dict__ = fields
        return result

    def write_csv(self, file: str | os.PathLike | TextIO) -> None:
        """CSV with header t,<states>,<outputs>; `file` is a path or an open text file."""
        if isinstance(file, (str, bytes)) or hasattr(file, "__fspath__"):
            with open(file, "w", newline="") as fh:
                self.write_csv(fh)
            return
        writer = csv.writer(file, lineterminator="\n")
        writer.writerow(("t",) + self.names)
        table = np.column_stack([self.t, self.states, self.outputs])
        for row in table:
            writer.writerow([repr(float(v)) for v in row])


class _MadeWhenRead:
    """A field of Result made when first read from what `Result._of_run` left in the instance under
    `_run_<name>`, by `make`; then kept in the instance's __dict__, where it is found first (this
    descriptor has no __set__): assigning the field, or a Result made by __init__, never runs it."""

    def __init__(self, name: str, make) -> None:
        self.name, self.source, self.make = name, "_run_" + name, make

    def __get__(self, result, owner=None):
        if result is None:  # (like a dataclass field with a default factory: no class attribute)
            raise AttributeError(f"type object {owner.__name__!r} has no attribute {self.name!r}")
        fields = result.__dict__
        source = fields.get(self.source, _ABSENT)
        if source is _ABSENT:  # (made meanwhile by another thread, or deleted)
            try:
                return fields[self.name]
            except KeyError:
                raise AttributeError(f"{type(result).__name__!r} object has no attribute {self.name!r}") from None
        value = fields.setdefault(self.name, self.make(source))
        fields.pop(self.source, None)
        return value


_ABSENT = object()


def _run_statistics(run) -> dict:
    return run.as_dict()


def _parameter_dict(values: tuple) -> dict:
    names, vector = values
    return dict(zip(names, vector.tolist()))


Result.stats = _MadeWhenRead("stats", _run_statistics)
Result.parameters = _MadeWhenRead("parameters", _parameter_dict)
_MADE_WHEN_READ = ("stats", "parameters")


MAX_OUTPUT_TIMES = 10_000_000  # rows of results kept in memory by one simulation
# The bytes of one simulation's results (times, states and outputs as doubles); simulate() refuses
# more before allocating anything (its argument `max_result_bytes` raises or lowers the limit).
MAX_RESULT_BYTES = 2 * 2**30


def real_number(name: str, value, *, finite: bool = True) -> float:
    """`value` as a float, or an ArgumentError naming the argument (a string is not a number)."""
    if type(value) is float:  # (the common case, without the conversion's checks)
        number = value
    else:
        try:
            if isinstance(value, (str, bytes)):
                raise TypeError
            number = float(value)
        except (TypeError, ValueError, OverflowError):
            raise ArgumentError(f"{name} must be a number, got {brief(value)}") from None
    if finite and not math.isfinite(number):
        raise ArgumentError(f"{name} must be a finite number, got {number}")
    return number


def brief(value) -> str:
    """repr(value), shortened for a message."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:28]}...{text[-28:]} ({len(text)} characters)"


def whole_number(name: str, value, low: int, high: int) -> int:
    """`value` as an int in low..high, or an ArgumentError naming the argument."""
    number = real_number(name, value)
    if not number.is_integer() or not low <= number <= high:
        raise ArgumentError(f"{name} must be an integer from {low} to {high}, got {brief(value)}")
    return int(number)


def vector_entries(name: str, names) -> tuple[tuple[int, ...], list[str]] | None:
    """The entries `name[i]` (a vector) or `name[i,j]` (a matrix) among `names`, with the shape;
    a matrix's structural zeros (entries without a name) are left out of the list."""
    prefix = name + "["
    found = [n for n in names if n.startswith(prefix) and n.endswith("]")]
    if not found:
        return None
    indices = []
    for n in found:
        try:
            indices.append(tuple(int(k) for k in n[len(prefix):-1].split(",")))
        except ValueError:
            return None
    if len({len(i) for i in indices}) != 1:
        return None
    if len(indices[0]) == 1:
        n = max(i[0] for i in indices)
        return (n,), [f"{name}[{k}]" for k in range(1, n + 1)] if len(indices) == n else None
    rows, cols = max(i[0] for i in indices), max(i[1] for i in indices)
    return (rows, cols), [f"{name}[{i},{j}]" for i in range(1, rows + 1) for j in range(1, cols + 1)]


def time_grid(t_end: float | None = None, dt: float | None = None, t_eval: ArrayLike | None = None,
              t0: float = 0.0) -> np.ndarray:
    """The output times of `simulate`: `t_eval` as given, or t0, t0 + dt, ... up to `t_end`."""
    return _output_times(t_end, dt, t_eval, real_number("t0", t0))


def _output_times(t_end, dt, t_eval, t0: float) -> np.ndarray:
    """time_grid for a t0 checked already (by simulate)."""
    if t_eval is not None:
        if t_end is not None or dt is not None:
            raise ArgumentError("give either t_eval or t_end (with dt), not both")
        return _given_times(t_eval, t0)
    if t_end is None:
        raise ArgumentError("give t_end (and optionally dt) or t_eval")
    t_end = real_number("t_end", t_end, finite=False)
    if not math.isfinite(t_end) or t_end <= t0:
        raise ArgumentError(f"t_end must be a finite time after t0 = {t0}, got {t_end}")
    dt = (t_end - t0) / 100 if dt is None else real_number("dt", dt, finite=False)
    if not math.isfinite(dt) or dt <= 0:
        raise ArgumentError(f"dt must be positive and finite, got {dt}")
    count = (t_end - t0) / dt  # (may overflow to inf for a tiny dt: compared, never converted)
    if not count < MAX_OUTPUT_TIMES:
        many = f"{count + 1:.4g}" if math.isfinite(count) else "too many"
        raise ArgumentError(f"dt = {dt:g} gives {many} output times from {t0:g} to {t_end:g}, more than "
                            f"{MAX_OUTPUT_TIMES}; choose a larger dt (the solver's own steps do not depend on it)")
    n = int(math.floor(count + 1e-9)) + 1
    times = t0 + dt * np.arange(n)
    if times[-1] < t_end - 1e-12 * max(1.0, abs(t_end)):
        times = np.append(times, t_end)
    return times


# Up to this many output times are checked in Python: numpy's checks cost more on a short grid
# (14 against 2 us for two times), which is most of a short simulate()'s own cost.
SHORT_GRID = 32


def _given_times(t_eval, t0: float) -> np.ndarray:
    if type(t_eval) in (list, tuple) and 0 < len(t_eval) <= SHORT_GRID:
        times = _short_grid(t_eval, t0)
        if times is not None:
            return times
    try:
        times = np.asarray(t_eval, dtype=float)
    except (TypeError, ValueError, OverflowError):  # ragged, not numbers, or an int beyond any float
        raise ArgumentError("t_eval must be a one-dimensional sequence of numbers (the output times)") from None
    if times.ndim > 1:
        raise ArgumentError(f"t_eval must be one-dimensional, got an array of shape {times.shape}")
    times = np.ascontiguousarray(times.reshape(-1))  # (the runtime reads it as it is)
    if times.size == 0:
        raise ArgumentError("t_eval is empty")
    if times.size > MAX_OUTPUT_TIMES:
        raise ArgumentError(f"t_eval has {times.size} times, more than {MAX_OUTPUT_TIMES}")
    # (array methods, not np.all/np.diff: this is most of simulate()'s own cost on a short call)
    if not np.isfinite(times).all():
        raise ArgumentError("t_eval contains NaN or infinite times")
    if (times[1:] < times[:-1]).any():
        raise ArgumentError("t_eval must be non-decreasing")
    if times[0] < t0:
        raise ArgumentError(f"t_eval starts at {times[0]} before t0 = {t0}")
    return times


def _short_grid(t_eval, t0: float) -> np.ndarray | None:
    """A short list of output times as an array, if they are plain numbers, finite, non-decreasing
    and from t0 on; None for anything else (the general checks then name what is wrong)."""
    last = t0
    for t in t_eval:
        if type(t) is not float and (type(t) is not int or abs(t) > 2**53):
            return None
        if not last <= t or not math.isfinite(t):
            return None
        last = t
    return np.array(t_eval, dtype=float)


def _name_table(argument: str, what: str, table) -> dict:
    """`params` or `initial`: a dict of names (strings) to values; None is an empty one."""
    if table is None:
        return {}
    if not isinstance(table, Mapping):
        raise ArgumentError(f"{argument} must be a dict of {what} names to values, got {brief(table)}")
    for name in table:
        if not isinstance(name, str):
            raise ArgumentError(f"{argument}: {what} names are strings, got {brief(name)}")
    return dict(table)


def _strings(table: dict) -> bool:
    """Whether every key of `table` is a string (str.join refuses anything else, in C)."""
    try:
        "".join(table)
    except TypeError:
        return False
    return True


def _shape_text(shape: tuple) -> str:
    return f"a vector of {shape[0]} entries" if len(shape) == 1 else f"a {shape[0]}x{shape[1]} matrix"


class Simulator:
    """Argument handling common to the C path and the reference."""

    def __init__(self, state_names, parameter_names, output_names, defaults, widths=(), input_names=(),
                 units=None) -> None:
        """`defaults`: for each parameter, then each input, a number, or (function, indices of the
        earlier parameters it reads) for a default written as an expression of them.  `widths`: the
        smoothing widths that read parameters, (description, (function, indices)), checked
        whenever a run overrides a parameter they read.  `input_names`: the top-level inputs,
        whose slots follow the parameters' in the vector the model functions read.  `units`:
        {name: unit} of the states, parameters and outputs that the model file gives one
        (ModelInfo.units)."""
        self.state_names = tuple(state_names)
        self.parameter_names = tuple(parameter_names)
        self.input_names = tuple(input_names)
        self._slot_names = self.parameter_names + self.input_names
        self.output_names = tuple(output_names)
        self.units = dict(units or {})
        # What every Result of this model shares (not copied per run: simulate_many makes many).
        self.result_units = {n: self.units[n] for n in self.state_names + self.output_names if n in self.units}
        self._defaults = list(defaults)
        self._widths = list(widths)
        self._index = {name: i for i, name in enumerate(self.parameter_names)}
        self._base: np.ndarray | None = None  # every parameter at its default
        self._affected: dict[frozenset, list[int]] = {}  # given parameters -> them and the defaults that read them, in order
        # the names of a `params` dict (in its order) seen before, all scalar parameters -> their
        # indices, and the affected parameters in order and as a set (parameter_vector)
        self._plans: dict[tuple, tuple] = {}
        self._readers: dict[int, list[int]] | None = None  # parameter -> the defaults that read it directly
        self._base_initial: np.ndarray | None = None  # the initial state at the defaults, checked
        self._checked_options: dict[tuple, SolverOptions] = {}  # solver_options' arguments -> their result
        self._last_options: tuple = ((), None)  # the last arguments found there (the objects) and their result
        self._refinement_memo: dict = {}  # refinement_levels' answers to (refine, max_refinements, sensitive)
        self._row_bytes = 8 * (1 + len(self.state_names) + len(self.output_names))  # of one output time's results

    @property
    def defaults(self) -> dict[str, float]:
        """Every parameter's default value, by name."""
        return dict(zip(self.parameter_names, self.parameter_vector(None)))

    def parameter_vector(self, params: dict | None) -> np.ndarray:
        """The parameter vector of the model: the defaults, with `params` (by name) set, followed by
        the inputs at their defaults (the vector the model functions read)."""
        if params is None and self._base is not None:
            return self._base.copy()
        plan = self._plans.get(tuple(params)) if type(params) is dict else None
        if plan is not None and _strings(params):  # (these names were checked before: scalar parameters)
            indices, affected, changed = plan
            values = self._evaluate(self._base.copy(), affected, dict(zip(indices, params.values())))
            self._check_widths(values, changed)
            return values
        given_names = params
        params = self._scalar_parameters(_name_table("params", "parameter", params))
        unknown = [k for k in params if k not in self._index]
        if unknown and unknown[0] in self.input_names:
            raise ArgumentError(f"params: {unknown[0]!r} is an input of the model, not a parameter; give it with "
                                f"inputs={{{unknown[0]!r}: ...}}")
        if unknown:
            raise ArgumentError(
                f"unknown parameter {unknown[0]!r}; the model's parameters are: {', '.join(self.parameter_names) or 'none'}")
        if self._base is None:
            self._base = self._evaluate(np.empty(len(self._slot_names)), range(len(self._slot_names)), {})
            self._base.flags.writeable = False  # (runs at the defaults read it as it is: _parameters_of_run)
        if not params:
            return self._base.copy()
        given = {self._index[k]: v for k, v in params.items()}
        # Only the defaults that read a given parameter (directly or through others) are evaluated
        # again: on the 3-D finger (933 parameters, most of them expressions) the whole list took
        # 2.7 ms, most of simulate()'s own cost.
        key = frozenset(given)
        if key not in self._affected:
            self._affected[key] = sorted(self._readers_of(key) | key)
        values = self._evaluate(self._base.copy(), self._affected[key], given)
        self._check_widths(values, set(self._affected[key]))
        if type(given_names) is dict and list(given_names) == list(params):  # (all scalar parameters, by name)
            if len(self._plans) >= 64:
                self._plans.clear()
            self._plans[tuple(params)] = (tuple(given), self._affected[key], set(self._affected[key]))
        return values

    def _check_widths(self, values: np.ndarray, changed: set) -> None:
        """A negative smoothing width would flip every switch it smooths and zero divides by zero:
        the bond-graph stage refuses them at the defaults, this at the parameters of a run."""
        for what, (function, used) in self._widths:
            if changed.isdisjoint(used):
                continue
            try:
                width = float(function(*(values[j] for j in used)))
            except (ArithmeticError, ValueError, TypeError):
                width = math.nan
            if not (math.isfinite(width) and width > 0):
                given = ", ".join(f"{self.parameter_names[j]} = {values[j]:g}" for j in used)
                raise ArgumentError(f"{what} must be positive and finite, got {width:g} with {given}")

    def _evaluate(self, values: np.ndarray, indices, given: dict) -> np.ndarray:
        """Set values[i] for i in `indices` (ascending: a default reads only earlier parameters)."""
        for i in indices:
            name = self._slot_names[i]
            if i in given:
                try:
                    v = float(given[i])
                except (TypeError, ValueError, OverflowError):
                    raise ArgumentError(f"parameter {name!r} must be a number, got {brief(given[i])}") from None
            else:
                d = self._defaults[i]
                try:
                    v = d[0](*(values[j] for j in d[1])) if isinstance(d, tuple) else d
                except (ArithmeticError, ValueError) as exc:  # math.sqrt(-1), 1/0, ...
                    raise ArgumentError(f"{self._kind_of_slot(i)} {name!r}: its default cannot be evaluated with "
                                        f"these parameters ({exc})") from None
            if isinstance(v, complex) or not math.isfinite(v):  # (-2)**0.5 is complex
                what = self._kind_of_slot(i)
                raise ArgumentError(f"{what} {name!r} is {v}; {what}s must be finite real numbers")
            values[i] = v
        return values

    def _kind_of_slot(self, i: int) -> str:
        return "parameter" if i < len(self.parameter_names) else "input"

    def _readers_of(self, given: frozenset) -> set[int]:
        """The parameters whose defaults read one of `given`, directly or through other defaults."""
        if self._readers is None:
            self._readers = {}
            for i, d in enumerate(self._defaults):
                for j in (d[1] if isinstance(d, tuple) else ()):
                    self._readers.setdefault(j, []).append(i)
        seen, todo = set(), list(given)
        while todo:
            for i in self._readers.get(todo.pop(), ()):
                if i not in seen:
                    seen.add(i)
                    todo.append(i)
        return seen

    def _scalar_parameters(self, params: dict) -> dict:
        """`{"rho": [a, b, c]}` -> `{"rho[1]": a, ...}` for a vector or matrix parameter; a matrix
        entry the model keeps as a structural zero must be given as 0."""
        out = {}
        for name, value in params.items():
            entries = None if name in self.parameter_names else vector_entries(name, self.parameter_names)
            if entries is None:
                out[name] = value
                continue
            shape, _ = entries
            try:
                array = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise ArgumentError(f"parameter {name!r} is {_shape_text(shape)}; give an array of numbers of "
                                    f"shape {shape}, got {brief(value)}") from None
            if array.ndim == 0:
                raise ArgumentError(f"parameter {name!r} is {_shape_text(shape)}; give an array of shape {shape}, "
                                    f"not the single number {brief(value)}")
            if array.shape != shape and not (len(shape) == 1 and array.shape == (shape[0], 1)):
                raise ArgumentError(f"parameter {name!r} has shape {shape}, got an array of shape {array.shape}")
            for index, v in np.ndenumerate(array.reshape(shape)):
                entry = f"{name}[{','.join(str(i + 1) for i in index)}]"
                if entry in self.parameter_names:
                    out[entry] = v
                elif v != 0:
                    raise ArgumentError(f"{entry} is a structural zero of the model (written as 0 in the "
                                        f"matrix); it cannot be set to {v}")
        return out

    def apply_initial(self, x0: np.ndarray, initial: dict | None) -> np.ndarray:
        """`x0` with the states named in `initial` set (a vector state by its name, or entry by entry)."""
        for name, value in _name_table("initial", "state", initial).items():
            entries = None if name in self.state_names else vector_entries(name, self.state_names)
            if entries is not None:
                raise ArgumentError(f"state {name!r} is {_shape_text(entries[0])}; set its entries one by one: "
                                    f"{', '.join(entries[1][:3])}{', ...' if len(entries[1]) > 3 else ''}")
            if name not in self.state_names:
                raise ArgumentError(f"unknown state {name!r}; the model's states are: {', '.join(self.state_names)}")
            try:
                x0[self.state_names.index(name)] = float(value)
            except (TypeError, ValueError):
                raise ArgumentError(f"initial value of {name!r} must be a number, got {brief(value)}") from None
        if all(map(math.isfinite, x0.tolist())):  # (the common case, in C)
            return x0
        bad = [n for n, v in zip(self.state_names, x0) if not math.isfinite(v)]
        if bad:
            raise ArgumentError(f"the initial value of state {bad[0]!r} is not finite ({x0[self.state_names.index(bad[0])]})")
        return x0

    def solver_options(self, rtol: float, atol: float | ArrayLike, max_steps: int, h_init: float = 0.0,
                       h_max: float = 0.0, max_order: int = 0, linear_solver: str = "auto",
                       max_events_per_interval: int = 10_000, delta_gamma_max: float = 0.0,
                       lsetup_frequency: int = 0, stability_limit_detection: bool | None = None,
                       max_refinements: int = 0) -> SolverOptions:
        """The solver settings of `simulate`, checked (an ArgumentError names a bad one).  The same
        arguments (equal, of the same types) give the same SolverOptions, checked once."""
        args = (rtol, atol, max_steps, h_init, h_max, max_order, linear_solver, max_events_per_interval,
                delta_gamma_max, lsetup_frequency, stability_limit_detection, max_refinements)
        last, options = self._last_options
        if len(last) == len(args) and all(map(operator.is_, args, last)):  # (the same objects as the last run's:
            return options  # the common case, a third of the cost of the key below)
        key = (args, tuple(map(type, args)))
        try:
            options = self._checked_options[key]
        except KeyError:
            options = self._check_solver_options(*args)
            if len(self._checked_options) >= 64:
                self._checked_options.clear()
            self._checked_options[key] = options
        except TypeError:  # (an unhashable atol, a list say, which may change: checked every time)
            return self._check_solver_options(*args)
        self._last_options = (args, options)  # (hashable arguments only, as in the dict)
        return options

    def _check_solver_options(self, rtol, atol, max_steps, h_init, h_max, max_order, linear_solver,
                              max_events_per_interval, delta_gamma_max, lsetup_frequency,
                              stability_limit_detection, max_refinements=0) -> SolverOptions:
        if not isinstance(linear_solver, str) or linear_solver not in LINEAR_SOLVERS:
            raise ArgumentError(f"linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {brief(linear_solver)}")
        rtol = real_number("rtol", rtol, finite=False)
        if not (math.isfinite(rtol) and rtol >= 0):
            raise ArgumentError(f"rtol must be a non-negative number, got {rtol}")
        if isinstance(atol, (int, float)):  # the common case, without numpy's overhead
            if not (math.isfinite(atol) and atol >= 0):
                raise ArgumentError("atol must be non-negative and finite")
            a = np.array([float(atol)])
        else:
            try:
                a = np.atleast_1d(np.asarray(atol, dtype=float)).ravel().copy()
            except (TypeError, ValueError):
                raise ArgumentError(f"atol must be a number or one number per state, got {brief(atol)}") from None
            if a.size not in (1, len(self.state_names)):
                raise ArgumentError(f"atol must be one number or one per state ({len(self.state_names)}), got {a.size}")
            if not np.isfinite(a).all() or (a < 0).any():
                raise ArgumentError("atol must be non-negative and finite")
        if real_number("max_steps", max_steps, finite=False) <= 0:
            raise ArgumentError(f"max_steps must be positive, got {max_steps}")
        steps = whole_number("max_steps", max_steps, 1, 2**63 - 1)  # (a C long)
        order = whole_number("max_order", max_order, 0, 5)
        h_first, h_largest = real_number("h_init", h_init), real_number("h_max", h_max)
        for name, h in (("h_init", h_first), ("h_max", h_largest)):
            if h < 0:
                raise ArgumentError(f"{name} must be 0 (the solver's choice) or positive, got {h}")
        if isinstance(max_events_per_interval, bool) or not isinstance(max_events_per_interval, (int, np.integer)) \
                or not 0 < max_events_per_interval < 2**62:
            raise ArgumentError(f"max_events_per_interval must be a positive integer, got {max_events_per_interval!r}")
        dgmax = real_number("delta_gamma_max", delta_gamma_max)
        if dgmax < 0:
            raise ArgumentError(f"delta_gamma_max must be 0 (CVODE's default, 0.3) or positive, got {dgmax}")
        setups = whole_number("lsetup_frequency", lsetup_frequency, 0, 2**62)
        if stability_limit_detection is not None and not isinstance(stability_limit_detection, bool):
            raise ArgumentError("stability_limit_detection must be None (the default), True or False, got "
                                f"{brief(stability_limit_detection)}")
        return SolverOptions(rtol, a, steps, h_first, h_largest, order, linear_solver, int(max_events_per_interval),
                             dgmax, setups, stability_limit_detection, max_refinements)

    def refinement_blocker(self, sensitive: bool) -> str | None:
        """Why this model's runs cannot be refined on their invariants (None: they can)."""
        return "the Python reference does not refine (it is the independent check of the compiled model)"

    def refinement_levels(self, refine, max_refinements, sensitive: bool) -> int:
        """simulate's `refine` and `max_refinements`, checked: how many refinements an interval may take
        (0: none).  refine=None refines where it can (a `constant` invariant, no sensitivities, no
        surface of time alone); True where it cannot is an ArgumentError that says why."""
        if refine is False:
            return 0
        fast = type(max_refinements) is int and (refine is None or refine is True)
        if fast:  # (simulate() asks at every call: the common arguments' answer is kept)
            levels = self._refinement_memo.get((refine, max_refinements, sensitive))
            if levels is not None:
                return levels
        levels = self._refinement_levels(refine, max_refinements, sensitive)
        if fast:
            self._refinement_memo[(refine, max_refinements, sensitive)] = levels
        return levels

    def _refinement_levels(self, refine, max_refinements, sensitive: bool) -> int:
        if refine is not None and not isinstance(refine, bool):
            raise ArgumentError(f"refine must be None (where the model allows it), True or False, got {brief(refine)}")
        levels = whole_number("max_refinements", max_refinements, 0, 50)
        if refine is False or levels == 0:
            return 0
        blocker = self.refinement_blocker(sensitive)
        if blocker is not None and refine:
            raise ArgumentError(f"refine=True: {blocker}")
        return 0 if blocker is not None else levels

    def check_result_size(self, rows: int, max_result_bytes: float, n_sens: int = 0) -> None:
        """Refuse, before anything is allocated, results larger than `max_result_bytes` (with the
        sensitivities: n_sens more values per state and output)."""
        if max_result_bytes is MAX_RESULT_BYTES and not n_sens and rows * self._row_bytes <= MAX_RESULT_BYTES:
            return  # (the default limit, met: the common case)
        limit = real_number("max_result_bytes", max_result_bytes, finite=False)
        size = rows * (1 + (1 + n_sens) * (len(self.state_names) + len(self.output_names))) * 8
        if size > limit:
            raise ArgumentError(
                f"the results would take {size / 2**30:.3g} GiB ({rows} output times x (t, "
                f"{len(self.state_names)} states, {len(self.output_names)} outputs{f', {n_sens} sensitivities of each' if n_sens else ''}) x 8 bytes), more than "
                f"max_result_bytes = {limit:.4g} ({limit / 2**30:.3g} GiB); choose fewer output times (a larger "
                "dt) or raise max_result_bytes")

    def _parameters_of_run(self, params: dict | None) -> np.ndarray:
        """parameter_vector(params), where a run only reads it: at the defaults the vector kept (read-only)."""
        if params is None and self._base is not None:
            return self._base
        return self.parameter_vector(params)

    def _initial_at(self, p: np.ndarray, params, initial) -> np.ndarray:
        """The initial state of a run, which only reads it: the model's for the parameters `p`, with
        `initial` set.  At the defaults (no `params`) it is the same every time, computed and
        checked once and kept read-only."""
        if params is not None or initial:
            return self.apply_initial(self.initial_state(p), initial)
        if self._base_initial is None:
            self._base_initial = self.apply_initial(self.initial_state(p), None)
            self._base_initial.flags.writeable = False
        return self._base_initial

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        """The initial state for the parameter vector `p` (each simulator computes it its own way)."""
        raise NotImplementedError

    supports_sensitivities = False  # the compiled model has them (CVODES); the reference has none

    def sensitivity_names(self, sensitivities) -> tuple[str, ...]:
        """The parameters of `simulate(sensitivities=...)`, checked: a name or a list of names."""
        if not self.supports_sensitivities:
            raise ArgumentError("sensitivities are computed by the compiled model (CVODES, in C); the pure-Python "
                                "reference does not compute them")
        names = [sensitivities] if isinstance(sensitivities, str) else sensitivities
        if isinstance(names, Mapping) or not hasattr(names, "__iter__"):
            raise ArgumentError(f"sensitivities must be a list of parameter names, got {brief(sensitivities)}")
        names = list(names)
        if not names:
            raise ArgumentError("sensitivities is empty: name the parameters, e.g. sensitivities=['k']")
        for name in names:
            if not isinstance(name, str):
                raise ArgumentError(f"sensitivities: parameter names are strings, got {brief(name)}")
            if name in self._index:
                continue
            entries = vector_entries(name, self.parameter_names)
            if entries:
                raise ArgumentError(f"sensitivities: parameter {name!r} is {_shape_text(entries[0])}; name its "
                                    f"entries: {', '.join(entries[1][:3])}{', ...' if len(entries[1]) > 3 else ''}")
            raise ArgumentError(f"sensitivities: unknown parameter {name!r}; the model's parameters are: "
                                f"{', '.join(self.parameter_names) or 'none'}")
        if len(set(names)) < len(names):
            twice = next(n for n in names if names.count(n) > 1)
            raise ArgumentError(f"sensitivities: parameter {twice!r} is named twice")
        return tuple(names)

    def default_slope(self, i: int, values: np.ndarray, tangent: dict) -> float:
        """d default_i / d theta along `tangent` ({parameter: d parameter / d theta}): central
        differences of its function (the compiled model differentiates its tree exactly)."""
        function, used = self._defaults[i]
        total = 0.0
        for position, j in enumerate(used):
            if not tangent.get(j):
                continue
            args = [values[u] for u in used]
            h = 1e-6 * max(1.0, abs(args[position]))
            args[position] += h
            up = function(*args)
            args[position] -= 2 * h
            total += (up - function(*args)) / (2 * h) * tangent[j]
        return float(total)

    def sensitivity_request(self, sensitivities, p: np.ndarray, params: dict | None, initial: dict | None,
                            method: str = "staggered", error_control: bool = True) -> SensitivityRequest:
        """The directions dp/dtheta_k of the named parameters at `p`: theta_k itself, and every default
        that reads it (directly or through others) unless that parameter was given in `params`."""
        names = self.sensitivity_names(sensitivities)
        if not isinstance(method, str) or method not in SENSITIVITY_METHODS:
            raise ArgumentError(f"sensitivity_method must be one of {', '.join(SENSITIVITY_METHODS)}, got {brief(method)}")
        given = {self._index[k] for k in self._scalar_parameters(_name_table("params", "parameter", params))}
        directions = np.zeros((len(names), len(p)))
        for k, name in enumerate(names):
            j = self._index[name]
            tangent = {j: 1.0}
            for i in sorted(self._readers_of(frozenset({j})) - given):
                d = self.default_slope(i, p, tangent)
                if not math.isfinite(d):
                    raise ArgumentError(f"sensitivities: the default of parameter {self.parameter_names[i]!r} cannot be "
                                        f"differentiated by {name!r} here (its slope is {d})")
                if d:
                    tangent[i] = d
            directions[k, list(tangent)] = list(tangent.values())
        scale = np.array([abs(p[self._index[n]]) or 1.0 for n in names])
        held = tuple(sorted(self.state_names.index(n) for n in _name_table("initial", "state", initial)
                            if n in self.state_names))
        return SensitivityRequest(names, directions, scale, held, method, bool(error_control))

    def _integrate(self, times, x0, p, options: SolverOptions, t0: float, progress: bool | None = False,
                   inputs: list | None = None):
        """Return (states, outputs, stats) at `times`; raise SimulationError on failure.  `inputs`: per
        input None or an InputTable (inputs.py; the constants are in p already)."""
        raise NotImplementedError

    def simulate(self, t_end: float | None = None, dt: float | None = None, t_eval: ArrayLike | None = None, *,
                 t0: float = 0.0, params: dict | None = None,
                 initial: dict | None = None, rtol: float = 1e-6, atol: float | ArrayLike = 1e-8,
                 max_steps: int = 10000,
                 h_init: float = 0.0, h_max: float = 0.0, max_order: int = 0,
                 linear_solver: str = "auto", max_events_per_interval: int = 10_000,
                 delta_gamma_max: float = 0.0, lsetup_frequency: int = 0,
                 stability_limit_detection: bool | None = None, strict: bool = False, max_result_bytes: float = MAX_RESULT_BYTES,
                 progress: bool | None = None, inputs: dict | None = None, sensitivities=None,
                 sensitivity_method: str = "staggered", sensitivity_error_control: bool = True,
                 refine: bool | None = None, max_refinements: int = 3) -> Result:
        """`max_events_per_interval`: more switching events than this between two output times stop the
        run (FBG_ERR_CHATTER), so that a chattering law cannot run on unnoticed.  `strict`: an
        invariant of the model that is violated raises InvariantError (by default it is reported in
        `result.violations` with an InvariantWarning).  `max_result_bytes`: larger results (times,
        states and outputs, 8 bytes each) are refused before anything is allocated.  `progress`: a
        tqdm bar at output times, None (default) for runs that take over 2 s, True from the start,
        False none; unless False, Ctrl-C raises `Interrupted` whose `.result` holds the rows up to
        then (fingerbg_compiler/progress.py).  `max_order` (1..5, 0: 5), `delta_gamma_max` (0: 0.3),
        `lsetup_frequency` (0: 20) and `stability_limit_detection` (None: off) tune CVODE's BDF: its
        highest order, how often it sets its Newton matrix up again, and whether it lowers the order
        where BDF's stability limits the step (docs/design.md, "Solver settings").  `inputs`: the
        top-level inputs by name, each a number, `(t, values)` (linear), `(t, values, "zoh")` or an
        `InputSignal` (fingerbg_compiler/inputs.py); the others keep their defaults.  `sensitivities`:
        parameter names whose forward sensitivities are integrated with the states (CVODES;
        `result.sensitivity(name, param)`; docs/analysis.md), `sensitivity_method` "staggered" or
        "simultaneous", and `sensitivity_error_control` whether they are in the local error test.
        `refine`: global error control on the model's `constant` invariants (docs/language.md,
        "Refinement"): an output interval that widens one's spread (max - min over the rows so far)
        beyond its budget (half the declared tolerance from the start, the other half in a line in
        time) by more than its own share is integrated again from its start at rtol and atol 10x
        tighter, up to `max_refinements` times, so that a run without an unresolved interval has
        ptp(value) <= tolerance(end) where the tolerance does not fall; `result.stats` counts `refinements`,
        `refined_intervals`, `refine_unresolved` (still over after the last) and `refine_tightest`.
        None (default): on where it applies (the compiled model, a `constant` invariant, no
        sensitivities, no surface of time alone), True: on or an ArgumentError that says why not,
        False: off (a run without an overspent interval is the same bit for bit either way)."""
        progress = checked_progress(progress)
        t0 = real_number("t0", t0)
        times = _output_times(t_end, dt, t_eval, t0)
        request_names = self.sensitivity_names(sensitivities) if sensitivities is not None else ()
        self.check_result_size(len(times), max_result_bytes, len(request_names))
        if inputs is None:  # (no input is given a signal or a value: p and x0 may be the ones kept)
            p = self._parameters_of_run(params)
            tabled = None
            x0 = self._initial_at(p, params, initial)
        else:
            p = self.parameter_vector(params)
            tables = self.input_signals(inputs, p)
            x0 = self.apply_initial(self.initial_state(p), initial)
            tabled = tables if any(t is not None for t in tables) else None
        levels = self.refinement_levels(refine, max_refinements, bool(request_names))
        options = self.solver_options(rtol, atol, max_steps, h_init, h_max, max_order, linear_solver,
                                      max_events_per_interval, delta_gamma_max, lsetup_frequency,
                                      stability_limit_detection, levels)
        if request_names:
            request = self.sensitivity_request(request_names, p, params, initial, sensitivity_method,
                                               sensitivity_error_control)
            states, outputs, run = self._integrate(times, x0, p, options, t0, progress, sensitivity=request,
                                                   inputs=tabled)
        else:
            states, outputs, run = self._integrate(times, x0, p, options, t0, progress, inputs=tabled)
        if type(run) is dict:  # (the reference's statistics, a dict with the warnings and sensitivities in it)
            sensitivity, notes = run.pop("sensitivities", None), run.pop("warnings", [])
        else:  # (the compiled model's: RunStatistics, the dict made when result.stats is first read)
            sensitivity, notes = run.sensitivities, run.warnings
        for note in notes:
            warnings.warn(note, SimulationWarning, stacklevel=2)
        result = Result._of_run(times, self.state_names, self.output_names, states, outputs, run,
                               (self.parameter_names, p), notes, self.result_units)
        if sensitivity is not None:
            result.sensitivity_parameters = request_names
            result.state_sensitivities, result.output_sensitivities = sensitivity
        return self.checked(result, strict) if self.invariants else result

    def input_signals(self, inputs: dict | None, p: np.ndarray) -> list:
        """simulate's `inputs`, checked: the constants written into their slots of p (after the
        parameters), and per input None or its InputTable."""
        from .inputs import InputTable, input_values

        values = input_values(self.input_names, inputs)
        first = len(self.parameter_names)
        for j, value in enumerate(values):
            if value is not None and not isinstance(value, InputTable):
                p[first + j] = value
        return [v if isinstance(v, InputTable) else None for v in values]

    invariants: tuple = ()  # ModelInfo.invariants: [name, kind, value index, tolerance index, where]

    def checked(self, result: Result, strict: bool) -> Result:
        """The result with the invariants checked on its output rows."""
        if not self.invariants or not len(result.t):
            return result
        counts, first, worst, excess = self.invariant_check(result.outputs)
        result.violations = [Violation(name, where, int(counts[k]), float(result.t[first[k]]),
                                       float(result.t[worst[k]]), float(excess[k]))
                             for k, (name, _, _, _, where) in enumerate(self.invariants) if counts[k]]
        if result.violations and strict:
            raise InvariantError(result.violations, result)
        for violation in result.violations:
            warnings.warn(str(violation), InvariantWarning, stacklevel=3)
        return result

    def invariant_check(self, y: np.ndarray):
        """Per invariant: rows violated, first and worst row, the worst excess (numpy; the compiled
        model does this in C, fbg_check_invariants, with the same rule)."""
        n = len(self.invariants)
        counts, first, worst, excess = np.zeros(n, int), np.full(n, -1), np.full(n, -1), np.zeros(n)
        for k, (_, kind, value, tol, _) in enumerate(self.invariants):
            if kind == "constant":
                e = np.abs(y[:, value] - y[0, value]) - y[:, tol]
                bad = ~np.isfinite(y[:, value]) | ~np.isfinite(y[:, tol])
            else:
                e, bad = -y[:, value], ~np.isfinite(y[:, value])
            e = np.where(bad, np.inf, e)
            rows = np.flatnonzero(e > 0)
            if rows.size:
                counts[k], first[k], worst[k] = rows.size, rows[0], rows[np.argmax(e[rows])]
                excess[k] = e[worst[k]]
        return counts, first, worst, excess
