"""Analysis about an operating point: linearisation and steady states of a compiled model.

`linearize` gives the state-space matrices of dx/dt = f(x, u, p, t), y = g(x, u, p, t) about a point:
A = df/dx is the generated analytic Jacobian evaluated in C (`Model.jacobian`, with the switching
modes of the point); C = dg/dx is derived here, analytically, by the same forward differentiation
of the output program (`jacobian.forward_gradients`, SymEngine) that gives the Jacobian, lambdified
like the reference simulator and evaluated at the point.  (Finite differences of the outputs in C
would need no front end, but they carry truncation error, and an output that switches, a max() or
a slack tendon, would be differenced across its kink.)  B = df/du and D = dg/du, the columns of the
model's top-level inputs (`input u = ...` at the top level of the model file), are derived the same
way, by forward differentiation of the right-hand side and output programs with respect to the
inputs' symbols.

`steady_state` solves f(x) = 0 with the analytic Jacobian by Levenberg-Marquardt (scipy's MINPACK),
with the switching modes frozen in each solve and solved again until the modes at the solution are
the modes it was solved with.  Two things a plain Newton solve gets wrong are handled:

* Conserved quantities.  A bond graph with redundant states (a joint angle integrated both by the
  joint and by its bodies, an energy integral W_diss) has a family of equilibria, not one; a
  simulation to rest picks the one with the conserved quantities of its start.  Linear conserved
  quantities are the left null space of A (w^T A = 0, so w^T x is constant along every trajectory);
  they are found at the guess (SVD of the equilibrated A) and kept at their values there.  A
  conserved quantity that is nonlinear in the states (a joint gap against the bodies' geometry) is
  kept to first order only: start from a guess near rest (e.g. a short simulation) for those.
* Held states.  `fixed={state: value}` holds a state by the variable conjugate to it at its
  element's port, as a hand or a clamp would: a C's displacement (a joint angle, a spring stretch)
  by an extra effort at the C's port (a force or moment across it), an I's momentum by an extra
  flow; the state's equation stays (it must be at rest too) and the held value replaces the state as
  an unknown by that extra effort or flow, which is reported (`SteadyState.holding`).  An auxiliary
  state (a `state` declaration) has no port: its own equation is dropped, and what is reported is
  the rate its equation would have (the holder cancels it).

`steady_state(sensitivities=[...])` also gives the derivatives of the equilibrium by parameters,
`SteadyState.sensitivity(name, param)`, by the implicit function theorem on the system solved: with
z = (free states, holding efforts) and F(z, p) = 0 its equations (the non-sink rows of
f + sum_k d_k lambda_k, with d_k = A[:, i_k] / slope_k the holder's direction, and W^T dx = 0 for
the conserved quantities, held at their values at the guess), dz/dp = -(dF/dz)^+ dF/dp, with
df/dp the generated sparse parameter Jacobian of the sensitivity library (sensitivity.py) and
A = df/dx the model's.  The holders' directions move with x and p: their derivatives are
d^2 f/dx dx_i and d^2 f/dp dx_i, taken as central differences of those analytic Jacobians along
the held state alone (truncation O(h^2), h = 1e-6), and the slope's own derivative by the
parameters from the element's law (sympy).  A sink state follows from its own equation.  The
modes are those of the solution: at a switch (a band exactly at zero tension) the derivative is
that of the side it was solved on.  An equilibrium whose system is singular there (not isolated:
a frictionless node between slack bands) has no derivative, and says so.
"""

import math
import weakref
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import sympy as sp

from .bondgraph import DISPLACEMENT, MOMENTUM, TIME
from .errors import FingerbgError
from .simulation import ArgumentError, brief, real_number

STATE_KINDS = {"q": "effort", "p": "flow", "aux": "rate"}  # what holds a state of each kind


class SteadyStateError(FingerbgError):
    """No steady state was found: the nonlinear solver failed, or the switching modes did not settle.
    `residual_norm` is the largest |dx/dt| reached (for held states, with the holding force), `x` the
    point reached (by state), `modes` the modes it was solved with."""

    def __init__(self, message: str, residual_norm: float, x: dict | None = None, modes=None):
        self.residual_norm = residual_norm
        self.x = x or {}
        self.modes = modes
        super().__init__(f"error: no steady state found: {message} (largest residual {residual_norm:.3g})")


class Mode(NamedTuple):
    """One eigenvalue of A (a complex pair once, with Im > 0) and its shape."""

    eigenvalue: complex
    natural_frequency: float  # |lambda| [rad/s]
    damped_frequency: float  # |Im lambda| [rad/s]
    damping_ratio: float  # -Re lambda / |lambda| (1 for a real negative eigenvalue, nan for 0)
    time_constant: float  # -1/Re lambda [s] (inf for a purely imaginary or zero one)
    shape: np.ndarray  # eigenvector, scaled so that its largest entry is 1
    states: tuple[str, ...]

    def dominant(self, count: int = 3) -> list[tuple[str, complex]]:
        """The states with the largest share of the mode, largest first."""
        order = np.argsort(-np.abs(self.shape))[:count]
        return [(self.states[i], complex(self.shape[i])) for i in order]


class Linearization(NamedTuple):
    """dx/dt = A dx + B du, dy = C dx + D du about an operating point (numpy arrays and the names
    of their rows and columns; the model's top-level inputs are the columns of B and D)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def eigenvalues(self) -> np.ndarray:
        """The eigenvalues of A, by increasing real part."""
        values = np.linalg.eigvals(self.A) if len(self.states) else np.zeros(0, complex)
        return values[np.lexsort((values.imag, values.real))]

    def modes(self) -> list[Mode]:
        """The modes of A, slowest decay first (a complex pair listed once, with Im > 0)."""
        if not len(self.states):
            return []
        values, vectors = np.linalg.eig(self.A)
        modes = []
        for k in np.lexsort((values.imag, -values.real)):
            lam = complex(values[k])
            if lam.imag < 0 and np.any(np.isclose(values, lam.conjugate(), rtol=1e-12, atol=0)):
                continue  # the conjugate of a pair already listed
            vector = vectors[:, k]
            vector = vector / vector[np.argmax(np.abs(vector))]
            size = abs(lam)
            modes.append(Mode(lam, size, abs(lam.imag), -lam.real / size if size else math.nan,
                              -1 / lam.real if lam.real else math.inf, vector, self.states))
        return modes


# ---------------------------------------------------------------------------------- operating point

def state_point(model, x, p: np.ndarray) -> np.ndarray:
    """The state vector of an operating point: None (the model's initial state), a dict of some
    states (the others initial), a SteadyState, or a full array in the model's state order."""
    if isinstance(x, SteadyState):
        x = x.x
    if x is None or isinstance(x, dict):
        return model.apply_initial(model.initial_state(p), x)
    try:
        array = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ArgumentError(f"x must be a dict of state names to values or an array of {len(model.state_names)} "
                            f"numbers, got {brief(x)}") from None
    if array.size != len(model.state_names):
        raise ArgumentError(f"x has {array.size} entries; the model has {len(model.state_names)} states")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise ArgumentError(f"the value of state {model.state_names[bad[0]]!r} in x is not finite ({array[bad[0]]})")
    return array


def input_point(model, u, p: np.ndarray) -> None:
    """Set the inputs of an operating point into their slots of p (after the parameters): u is None
    (the defaults), a dict of some inputs (the others at their defaults) or an array of all of them."""
    names, first = model.input_names, len(model.parameter_names)
    if u is None:
        return
    if isinstance(u, dict):
        for name, value in u.items():
            if name not in names:
                raise ArgumentError(f"u: unknown input {name!r}; the model's inputs are: {', '.join(names) or 'none'}")
            p[first + names.index(name)] = real_number(f"u[{name!r}]", value)
        return
    try:
        array = np.array(u, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ArgumentError(f"u must be a dict of input names to values or an array of {len(names)} numbers, "
                            f"got {brief(u)}") from None
    if array.size != len(names):
        raise ArgumentError(f"u has {array.size} entries; the model has {len(names)} inputs"
                            + (f" ({', '.join(names)})" if names else ""))
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        raise ArgumentError(f"the value of input {names[bad[0]]!r} in u is not finite ({array[bad[0]]})")
    p[first:first + len(names)] = array


def linearize(model, x=None, u=None, params: dict | None = None, t: float | None = None,
              outputs=None) -> Linearization:
    """The linearisation of `model` about (x, u, params, t); `outputs` names the rows of C (outputs
    or states; None: every output of the model, () none).  About a SteadyState, params and t
    default to its own, and its modes are used; otherwise t defaults to 0 and the modes are those of
    the point.  `u`: the inputs, a dict by name or an array (None: their defaults)."""
    if isinstance(x, SteadyState):
        params = x.params if params is None else params
        t = x.t if t is None else t
    t = real_number("t", 0.0 if t is None else t)
    p = model.parameter_vector(params)
    input_point(model, u, p)
    x0 = state_point(model, x, p)
    # (a steady state's own modes: one that lies on a switch was accepted with the mode it was solved with)
    modes = x.modes if isinstance(x, SteadyState) else model.mode_vector(t, x0, p)
    pm = np.concatenate([p, modes])
    A = model.jacobian_with_modes(t, x0, pm)
    names = tuple(model.output_names if outputs is None else _names("outputs", outputs))
    C = output_jacobian(model, names, t, x0, pm)
    B, D = input_jacobians(model, names, t, x0, pm)
    return Linearization(A, B, C, D, model.state_names, model.input_names, names)


def _names(argument: str, names) -> list[str]:
    if isinstance(names, str):
        return [names]
    try:
        names = list(names)
    except TypeError:
        raise ArgumentError(f"{argument} must be a list of names, got {brief(names)}") from None
    for name in names:
        if not isinstance(name, str):
            raise ArgumentError(f"{argument}: names are strings, got {brief(name)}")
    return names


# ---------------------------------------------------------------------------------- dy/dx

_GRADIENTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> {names: function}


def output_jacobian(model, names: tuple[str, ...], t: float, x: np.ndarray, pm: np.ndarray) -> np.ndarray:
    """dy/dx of the named outputs (a state's row is a unit row) at (t, x), analytically."""
    n = len(model.state_names)
    rows = np.zeros((len(names), n))
    wanted = []
    for i, name in enumerate(names):
        if name in model.state_names:
            rows[i, model.state_names.index(name)] = 1.0
        elif name in model.output_names:
            wanted.append((i, name))
        else:
            raise ArgumentError(f"unknown output {name!r}; the model's outputs are: {', '.join(model.output_names) or 'none'}"
                                f" (a state's name gives its unit row)")
    if wanted:
        key = tuple(dict.fromkeys(name for _, name in wanted))
        gradient = _gradient(model, "outputs", "states", key, t, x, pm)
        for i, name in wanted:
            rows[i] = gradient[key.index(name)]
    return rows


def input_jacobians(model, names: tuple[str, ...], t: float, x: np.ndarray, pm: np.ndarray):
    """B = df/du and D = dy/du of the named outputs (a state's row is zero) at (t, x), analytically."""
    n, m = len(model.state_names), len(model.input_names)
    B, D = np.zeros((n, m)), np.zeros((len(names), m))
    if not m:
        return B, D
    B[:] = _gradient(model, "derivatives", "inputs", (), t, x, pm)
    outputs = tuple(dict.fromkeys(name for name in names if name in model.output_names))
    if outputs:
        gradient = _gradient(model, "outputs", "inputs", outputs, t, x, pm)
        for i, name in enumerate(names):
            if name in outputs:
                D[i] = gradient[outputs.index(name)]
    return B, D


def _gradient(model, of: str, by: str, names: tuple[str, ...], t: float, x, pm) -> np.ndarray:
    """The dense gradient of the derivatives (of="derivatives") or of the named outputs by the
    states or the inputs (by), at (t, x, pm); the function is derived once per model and request."""
    memo = _GRADIENTS.setdefault(model, {})
    key = (of, by, names)
    if key not in memo:
        memo[key] = _gradient_function(model.equations, of, by, names)
    evaluate, entries, shape = memo[key]
    values = np.asarray(evaluate(float(t), list(x), list(pm)), dtype=float).reshape(-1)
    gradient = np.zeros(shape)
    for (row, col), value in zip(entries, values):
        gradient[row, col] = value
    return gradient


def _gradient_function(equations, of: str, by: str, names: tuple[str, ...]):
    """The derivative or output program differentiated by the states or the inputs, as a function
    (t, x, p) -> the nonzero entries, their (row, column), and the gradient's shape."""
    from .jacobian import forward_gradients
    from .reference import _function, _safe_symbols
    from .sequence import prune

    if of == "derivatives":
        exprs, names, steps = list(equations.derivatives), equations.state_names, equations.assignments
        order = {name: k for k, name in enumerate(names)}
    else:
        exprs = [o.expr for o in equations.outputs if o.name in names]
        order = {o.name: k for k, o in enumerate(o for o in equations.outputs if o.name in names)}
        steps = equations.output_assignments
    seeds = equations.states if by == "states" else equations.inputs
    program = prune(list(steps), exprs)
    added, gradient = forward_gradients([s.symbol for s in seeds], [s.name for s in seeds], program)
    # The output program's shared subexpressions may be conditions (q > 0 of a switch), whose derivative
    # sympy leaves unevaluated: it is zero wherever the condition does not change.
    added = [a.with_exprs([_without_condition_derivatives(e) for e in a.exprs]) for a in added]
    entries, values = [], []
    for name in names:
        for col, value in sorted(gradient(exprs[order[name]]).items()):
            entries.append((names.index(name), col))
            values.append(_without_condition_derivatives(value))
    t, xs, ps, table = _safe_symbols(equations)
    return _function([t, xs, ps], program + added, values, table, "g"), entries, (len(names), len(seeds))


def _without_condition_derivatives(expr: sp.Expr) -> sp.Expr:
    if not expr.has(sp.Derivative):
        return expr
    return expr.replace(lambda d: isinstance(d, sp.Derivative) and isinstance(d.expr, sp.logic.boolalg.Boolean),
                        lambda d: sp.Integer(0))


# ---------------------------------------------------------------------------------- steady states

@dataclass
class SteadyState:
    """An equilibrium: `x` (in the model's state order; `state["name"]` by name), the outputs there,
    the efforts, flows or rates that hold the `fixed` states (`holding`), and its stability."""

    x: np.ndarray
    state_names: tuple[str, ...]
    outputs: dict
    holding: dict  # held state -> the effort (C), flow (I) or rate (aux) its holder adds
    holding_kind: dict  # held state -> "effort" | "flow" | "rate"
    modes: np.ndarray  # the switching modes at the solution
    residual_norm: float  # max |dx/dt| at the solution (with the holders)
    eigenvalues: np.ndarray  # of A at the solution (of the free model; empty with held states)
    stable: bool | None  # all eigenvalues but the conserved quantities' zeros in Re < 0; None when held
    conserved: int  # conserved quantities kept at their values at the guess
    iterations: int  # Jacobian evaluations, over all mode rounds
    mode_rounds: int
    t: float  # the time the laws were taken at
    params: dict = field(default_factory=dict)
    # steady_state(sensitivities=...): the parameters, and d(states), d(outputs), d(holding) by each (rows)
    sensitivity_names: tuple[str, ...] = ()
    state_sensitivities: np.ndarray | None = None  # (n_sens, n_states)
    output_sensitivities: np.ndarray | None = None  # (n_sens, n_outputs)
    holding_sensitivities: dict = field(default_factory=dict)  # held state -> (n_sens,)

    def __getitem__(self, name: str) -> float:
        if name in self.state_names:
            return float(self.x[self.state_names.index(name)])
        if name in self.outputs:
            return float(self.outputs[name])
        raise KeyError(f"no state or output named {name!r}")

    def sensitivity(self, name: str, param: str) -> float:
        """d name / d param at the equilibrium (a state or an output; steady_state(sensitivities=[param]))
        with the held states held and the conserved quantities kept."""
        if param not in self.sensitivity_names:
            asked = ", ".join(self.sensitivity_names) or "none (steady_state(sensitivities=[...]) computes them)"
            raise ArgumentError(f"no sensitivities by {param!r} were computed; those computed: {asked}")
        k = self.sensitivity_names.index(param)
        if name in self.state_names:
            return float(self.state_sensitivities[k, self.state_names.index(name)])
        if name in self.outputs:
            return float(self.output_sensitivities[k, list(self.outputs).index(name)])
        raise ArgumentError(f"no state or output named {name!r}")

    def as_dict(self) -> dict[str, float]:
        """Every state and output by name."""
        return {**dict(zip(self.state_names, map(float, self.x))), **self.outputs}


@dataclass(frozen=True)
class _Held:
    index: int
    value: float
    kind: str  # "effort" | "flow" | "rate"
    slope: float  # d(effort)/dq of a C, d(flow)/dp of an I at the held value (1 for a rate)


def _held_states(model, fixed, p: np.ndarray, t: float) -> list[_Held]:
    if fixed is None:
        return []
    if not isinstance(fixed, dict):
        raise ArgumentError(f"fixed must be a dict of state names to values, got {brief(fixed)}")
    held = []
    for name, value in fixed.items():
        if name not in model.state_names:
            raise ArgumentError(f"fixed: unknown state {name!r}; the model's states are: {', '.join(model.state_names)}")
        value = real_number(f"fixed[{name!r}]", value)
        kind, slope = _holder(model, name, value, p, t)
        held.append(_Held(model.state_names.index(name), value, kind, slope))
    return held


def _law_slope(model, index: int):
    """The element of state `index` (a C or an I), its energy variable and the slope of its law,
    d(effort)/dq or d(flow)/dp, as a sympy expression (of the energy, the parameters and t)."""
    state = model.equations.states[index]
    element = model.causal.graph.element(state.element)
    energy = DISPLACEMENT if state.kind == "q" else MOMENTUM
    return element, energy, sp.diff(element.law, energy)  # (a sympy expression already: no text is parsed)


_SLOTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> {parameter symbol: its slot in p}


def parameter_slots(model) -> dict:
    """{parameter symbol: its index in p} of `model` (made once per model)."""
    if model not in _SLOTS:
        _SLOTS[model] = {q.symbol: j for j, q in enumerate(model.equations.parameters)}
    return _SLOTS[model]


def _law_values(model, expr: sp.Expr, energy, value: float, p: np.ndarray, t: float) -> dict:
    """The values of the symbols `expr` reads: the parameters (from p), the energy variable and t."""
    slots = parameter_slots(model)
    values = {q: sp.Float(float(p[slots[q]])) for q in expr.free_symbols if q in slots}
    values.update({energy: sp.Float(value), TIME: sp.Float(t)})
    return values


def _holder(model, name: str, value: float, p: np.ndarray, t: float) -> tuple[str, float]:
    """What holds state `name` (an effort, flow or rate) and the slope of its element's law there:
    the holder's effort on a C enters the equations as A[:, i] / slope."""
    state = model.equations.states[model.state_names.index(name)]
    kind = STATE_KINDS[state.kind]
    if state.kind == "aux":
        return kind, 1.0
    element, energy, slope = _law_slope(model, model.state_names.index(name))
    slope = slope.xreplace(_law_values(model, slope, energy, value, p, t))
    if slope.free_symbols or not slope.is_number:
        raise ArgumentError(f"fixed: state {name!r} cannot be held: the law of {element.kind} {element.name} "
                            f"({element.law_text}) reads more than its own state and the parameters")
    slope = float(slope)
    if slope == 0 or not math.isfinite(slope):
        raise ArgumentError(f"fixed: state {name!r} cannot be held at {value}: the slope of its law "
                            f"({element.law_text}) is {slope} there, so an {kind} at its port does not act")
    return kind, slope


def equilibrated(M: np.ndarray, passes: int = 4):
    """D_r M D_c with rows and columns scaled to unit max (a few alternating passes), and the diagonals
    of D_r and D_c: the finger's Jacobian spans 1e-6 to 1e10, beyond what an unscaled rank decision or
    least-squares solve can tell from round-off."""
    rows, cols = np.ones(M.shape[0]), np.ones(M.shape[1])
    scaled = M.copy()
    for _ in range(passes):
        r = np.max(np.abs(scaled), axis=1, initial=0.0)
        r[r == 0] = 1.0
        scaled /= r[:, None]
        rows /= r
        c = np.max(np.abs(scaled), axis=0, initial=0.0)
        c[c == 0] = 1.0
        scaled /= c[None, :]
        cols /= c
    return scaled, rows, cols


def conserved_directions(A: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """The directions w (orthonormal columns) of the linear conserved quantities w^T x of
    dx/dt = f near a point with Jacobian A: the left null space of A (w^T A = 0), which also holds
    the quantities an equilibrium leaves free (an energy integral, the position of a free mass).  A
    is equilibrated first (rows and columns scaled to unit max), so that the stiff and the slow
    parts of a model do not pass for a rank defect of each other."""
    if A.shape[0] == 0:
        return np.zeros((0, 0))
    scaled, rows, _ = equilibrated(A)
    u, s, _ = np.linalg.svd(scaled)
    null = u[:, s <= tol * max(s[0], 1e-300)]
    if not null.shape[1]:
        return null
    w, _ = np.linalg.qr(rows[:, None] * null)  # (scaled = D_r A D_c: a left null vector v of it is D_r v of A)
    return w


MAX_MODE_ROUNDS = 20  # solves with the modes of the last solution before the modes are said not to settle


def steady_state(model, params: dict | None = None, guess=None, fixed: dict | None = None, *, t: float = 0.0,
                 settle: float = 0.0, steps: int = 1, tol: float = 1e-9, max_iterations: int = 100,
                 sensitivities=None) -> SteadyState:
    """An equilibrium of `model` near `guess` (None: the initial state; a dict of some states, an
    array, a SteadyState, or a Result, whose last row is taken), with the states in `fixed` held at
    their values; laws that vary in time are taken at t.  `settle` > 0 first simulates that long
    from the guess (from t; the equilibrium is then solved for at t + settle), which brings a far
    guess near rest with its conserved quantities kept exactly (see the module docstring).  `steps`
    > 1 moves the held states from their values at the guess to `fixed` in that many equal steps,
    each solved from the last, with the conserved quantities taken again at each equilibrium (a
    nonlinear one is then kept to O(step), not O(distance)).
    Converged when max |dx/dt| <= tol * max(1, max |dx/dt| at the guess).  `sensitivities`: parameter
    names; the equilibrium's derivatives by them (`SteadyState.sensitivity`; module docstring)."""
    t = real_number("t", t)
    p = model.parameter_vector(params)
    request = None if sensitivities is None else model.sensitivity_request(sensitivities, p, params, None)
    x = state_point(model, _last_row(guess, model), p)
    if request is not None:  # the conserved quantities are kept at the guess's: their derivatives are the guess's
        kept = _guess_sensitivities(model, guess, p, t, x, request.directions)
    if real_number("settle", settle) < 0:
        raise ArgumentError(f"settle must be a non-negative time, got {settle}")
    if settle and fixed:
        raise ArgumentError("settle simulates the free model: it cannot be combined with fixed (give a guess instead)")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ArgumentError(f"steps must be a positive integer, got {brief(steps)}")
    if settle:
        run = model.simulate(t_eval=[t, t + settle], t0=t, params=params, initial=dict(zip(model.state_names, x)),
                             rtol=1e-8, atol=1e-10, max_steps=10**7)
        x, t = run.states[-1].copy(), t + settle
    targets = _held_states(model, fixed, p, t)
    iterations = rounds = 0
    for step in range(1, steps + 1):
        held = [_partway(model, h, x[h.index], steps - step + 1, p, t) for h in targets]
        x, lam, modes, norm, conserved, count, round_ = _equilibrium(model, p, t, x, held, tol, max_iterations)
        iterations, rounds = iterations + count, rounds + round_
    result = _steady_result(model, p, t, x, lam, targets, modes, norm, conserved, iterations, rounds)
    if request is not None:
        dx, dy, dlam = steady_sensitivities(model, p, t, x, lam, targets, modes, request.directions, kept)
        result.sensitivity_names = request.names
        result.state_sensitivities, result.output_sensitivities = dx, dy
        result.holding_sensitivities = {model.state_names[h.index]: dlam[:, k] for k, h in enumerate(targets)}
    return result


def _partway(model, h: _Held, current: float, remaining: int, p, t) -> _Held:
    """A held state moved 1/remaining of the way from `current` to its target."""
    if remaining == 1:
        return h
    value = current + (h.value - current) / remaining
    slope = 1.0 if h.kind == "rate" else _holder(model, model.state_names[h.index], value, p, t)[1]
    return _Held(h.index, value, h.kind, slope)


def _equilibrium(model, p, t, x, held, tol, max_iterations):
    """One equilibrium from x with `held` held, its modes consistent: (x, holding, modes, residual,
    conserved quantities kept, Jacobian evaluations, mode rounds)."""
    reference = x.copy()  # the conserved quantities' values are those here, before any state is moved to be held
    x = x.copy()
    for h in held:
        x[h.index] = h.value
    modes = model.mode_vector(t, x, p)
    f0 = model.rhs_with_modes(t, x, np.concatenate([p, modes]))
    if not np.isfinite(f0).all():
        bad = int(np.flatnonzero(~np.isfinite(f0))[0])
        raise ArgumentError(f"the equations cannot be evaluated at the guess: d({model.state_names[bad]})/dt is {f0[bad]}")
    limit = tol * max(1.0, float(np.max(np.abs(f0), initial=0.0)))
    problem = _Problem(model, p, t, held, reference, modes)
    seen, iterations = [], 0
    for round_ in range(1, MAX_MODE_ROUNDS + 1):
        x, lam, norm, evaluations = problem.solve(x, modes, limit, max_iterations)
        iterations += evaluations
        settled = model.mode_vector(t, x, p)
        if norm <= limit and not np.array_equal(settled, modes):
            # on a switch (a velocity-sign switch at rest): the point is an equilibrium with its own modes too
            norm_settled = float(np.max(np.abs(problem.residual(x, lam, settled)), initial=0.0))
            if norm_settled <= limit:
                modes, norm = settled, norm_settled
        if norm <= limit and np.array_equal(settled, modes):
            return x, lam, modes, norm, problem.W.shape[1], iterations, round_
        seen.append(modes)
        if norm > limit and (np.array_equal(settled, modes) or any(np.array_equal(settled, s) for s in seen)):
            worst = model.state_names[int(np.argmax(np.abs(problem.residual(x, lam, modes)[:len(x)])))]
            raise SteadyStateError(f"the solver stopped {norm:.3g} from rest (tolerance {limit:.3g}), worst in "
                                   f"d({worst})/dt; try another guess (a state nearer rest, e.g. the end of a "
                                   "short simulation: settle=...; or hold in steps=...)", norm,
                                   dict(zip(model.state_names, x)), modes)
        if any(np.array_equal(settled, s) for s in seen):
            flipping = [model.info.surfaces[k] for k in np.flatnonzero(settled != modes)]
            raise SteadyStateError("the switching modes do not settle: at the solution for one mode set the "
                                   f"switches {'; '.join(flipping)} are on the other side, and back again",
                                   norm, dict(zip(model.state_names, x)), modes)
        modes = settled
    raise SteadyStateError(f"the switching modes changed in each of {MAX_MODE_ROUNDS} solves", norm,
                           dict(zip(model.state_names, x)), modes)


def sink_states(*jacobians: np.ndarray) -> np.ndarray:
    """The states no other state's rate reads (column i zero off the diagonal in every one of
    `jacobians`, A at a few points): an energy integral, the bristle state of a friction law whose
    coefficient is 0.  They cannot move the rest of the model, so they are solved for after it, each
    from its own equation (the rank decisions of the conserved quantities would otherwise see their
    weak decay, 1e-3 /s for a bristle, as noise).  (At one point alone a column can vanish by
    accident: the lever of a string at zero tension.)"""
    off = np.zeros(jacobians[0].shape, dtype=bool)
    for A in jacobians:
        off |= np.abs(A) > 0
    np.fill_diagonal(off, False)
    return np.flatnonzero(~off.any(axis=0))


def _last_row(guess, model):
    """A simulation result as a guess: its last states."""
    if hasattr(guess, "states") and hasattr(guess, "state_names") and not isinstance(guess, SteadyState):
        if tuple(guess.state_names) != model.state_names:
            raise ArgumentError("guess is a result of another model (its states differ)")
        return np.asarray(guess.states[-1], dtype=float)
    return guess


class _Problem:
    """f(x) + sum_k G_k lambda_k = 0 and W^T (x - x_ref) = 0 in the unknowns (free states, lambda),
    without the sink states (`sink_states`), which are set from their own equations afterwards.

    The conserved quantities c(x) are kept to second order in the distance from x_ref: their
    gradients are the left null space W(x) of A, and c(x) - c(x_ref) = (W(x_ref) + W(x))^T (x - x_ref)/2
    + O(|x - x_ref|^3) (the trapezoidal rule along the segment), so the solve is repeated with the
    null space at its solution until that stops moving.  (With W(x_ref) alone, a joint gap that the
    cartilage spring stores beside the bodies' geometry drifts by ~L dtheta^2/2 per held step: tens of
    micrometres for 10 degrees, which a tendon of 25 kN/m turns into newtons.)"""

    def __init__(self, model, p, t, held, x_ref, modes) -> None:
        self.model, self.p, self.t, self.held = model, p, t, held
        n = len(model.state_names)
        pm = np.concatenate([p, modes])
        held_index = {h.index for h in held}
        shifted = x_ref + 1e-3 * (np.abs(x_ref) + 1e-3) * np.random.default_rng(0).choice((-1.0, 1.0), n)
        sinks = sink_states(model.jacobian_with_modes(t, x_ref, pm), model.jacobian_with_modes(t, shifted, pm))
        self.sinks = np.array([i for i in sinks if i not in held_index], dtype=int)
        self.rows = np.setdiff1d(np.arange(n), self.sinks)  # the equations solved (the sinks' come after)
        self.free = np.array([i for i in self.rows if i not in held_index], dtype=int)
        self.x_ref = x_ref
        self.W_ref = self.conserved_at(x_ref, modes)
        self.W = self._kept(self.W_ref)

    def conserved_at(self, x, modes) -> np.ndarray:
        """The conserved directions at x (full length, zero on the sinks)."""
        A = self.model.jacobian_with_modes(self.t, x, np.concatenate([self.p, modes]))
        reduced = conserved_directions(A[np.ix_(self.rows, self.rows)])
        W = np.zeros((len(self.x_ref), reduced.shape[1]))
        W[self.rows] = reduced
        return W

    def _kept(self, W) -> np.ndarray:
        # a conserved quantity of held states alone cannot be kept (the holder sets it)
        return W[:, np.linalg.norm(W[self.free], axis=0) > 1e-8] if W.size else W

    def midpoint(self, x, modes) -> bool:
        """Take the conserved directions halfway between x_ref and x (trapezoidal rule); False if the
        null space at x has another dimension (then W(x_ref) is kept)."""
        W_x = self.conserved_at(x, modes)
        if W_x.shape != self.W_ref.shape:
            return False
        aligned = W_x @ (W_x.T @ self.W_ref)  # the columns of W(x_ref) projected on the null space at x
        W = self._kept((self.W_ref + aligned) / 2)
        if W.shape[1] != self._kept(self.W_ref).shape[1]:
            return False
        self.W = W
        return True

    def _parts(self, z, modes):
        x = self.x_now.copy()
        for h in self.held:
            x[h.index] = h.value
        x[self.free] = z[:len(self.free)]
        return x, z[len(self.free):], np.concatenate([self.p, modes])

    def _directions(self, A):
        n = A.shape[0]
        columns = [np.eye(n)[:, h.index] if h.kind == "rate" else A[:, h.index] / h.slope for h in self.held]
        return np.column_stack(columns) if columns else np.zeros((n, 0))

    def residual(self, x, lam, modes):
        """Every state's rate (with the holders) and the conserved quantities' changes."""
        pm = np.concatenate([self.p, modes])
        f = self.model.rhs_with_modes(self.t, x, pm)
        if self.held:
            f = f + self._directions(self.model.jacobian_with_modes(self.t, x, pm)) @ lam
        return np.concatenate([f, self.W.T @ (x - self.x_ref)])

    def _solved(self, r) -> np.ndarray:
        n = len(self.x_ref)
        return np.concatenate([r[:n][self.rows], r[n:]])

    def settle_sinks(self, x, modes, sweeps: int = 8) -> np.ndarray:
        """The sink states from their own equations (Newton on each; they do not read each other)."""
        x = x.copy()
        if not self.sinks.size:
            return x
        pm = np.concatenate([self.p, modes])
        for _ in range(sweeps):
            f = self.model.rhs_with_modes(self.t, x, pm)[self.sinks]
            slope = np.diag(self.model.jacobian_with_modes(self.t, x, pm))[self.sinks]
            active = slope != 0  # (an energy integral's rate does not read it: nothing to solve)
            if not np.any(active & (f != 0)):
                break
            x[self.sinks[active]] -= f[active] / slope[active]
        return x

    def jacobian(self, z, modes) -> np.ndarray:
        x, _, pm = self._parts(z, modes)
        A = self.model.jacobian_with_modes(self.t, x, pm)
        top = np.hstack([A[np.ix_(self.rows, self.free)], self._directions(A)[self.rows]])
        bottom = np.hstack([self.W[self.free].T, np.zeros((self.W.shape[1], len(self.held)))])
        return np.vstack([top, bottom])

    def fun(self, z, modes) -> np.ndarray:
        x, lam, _ = self._parts(z, modes)
        r = self._solved(self.residual(x, lam, modes))
        return np.where(np.isfinite(r), r, 1e300)  # (a huge residual rejects the step: MINPACK cannot take NaN)

    def newton(self, z, modes, limit, iterations: int):
        """Gauss-Newton steps (least squares: the system is overdetermined by the conserved quantities)
        halved until the residual falls; (z, its residual, Jacobian evaluations)."""
        r = self.fun(z, modes)
        norm = float(np.max(np.abs(r), initial=0.0))
        for count in range(1, iterations + 1):
            if norm <= limit:
                return z, norm, count - 1
            scaled, rows, cols = equilibrated(self.jacobian(z, modes))
            if not np.isfinite(scaled).all():
                return z, norm, count  # (the equations cannot be differentiated here: left to the caller)
            step = cols * np.linalg.lstsq(scaled, -rows * r, rcond=None)[0]
            for _ in range(30):
                trial = self.fun(z + step, modes)
                trial_norm = float(np.max(np.abs(trial), initial=0.0))
                if trial_norm < norm:
                    break
                step = step / 2
            else:
                return z, norm, count
            z, r, norm = z + step, trial, trial_norm
        return z, norm, iterations

    def solve(self, x, modes, limit, max_iterations, passes: int = 4):
        """The equilibrium from x (Newton, then Levenberg-Marquardt if it stalls), solved again with the
        conserved directions at the midpoint until the solution meets them (`midpoint`); then the
        sinks: (x, holding, residual, Jacobian evaluations)."""
        x, lam, count = self._solve_once(x, modes, limit, max_iterations)
        for _ in range(passes if self.W.shape[1] else 0):
            if not self._converged(x, lam, modes, limit) or not self.midpoint(x, modes):
                break
            if float(np.max(np.abs(self.W.T @ (x - self.x_ref)), initial=0.0)) <= limit:
                break
            x, lam, more = self._solve_once(x, modes, limit, max_iterations)
            count += more
        x = self.settle_sinks(x, modes)
        norm = float(np.max(np.abs(self.residual(x, lam, modes)), initial=0.0))
        return x, lam, norm, count

    def _converged(self, x, lam, modes, limit) -> bool:
        r = self._solved(self.residual(x, lam, modes))
        return bool(np.all(np.isfinite(r)) and np.max(np.abs(r), initial=0.0) <= limit)

    def _solve_once(self, x, modes, limit, max_iterations):
        from scipy.optimize import least_squares

        self.x_now = x.copy()
        for h in self.held:
            self.x_now[h.index] = h.value
        z = np.concatenate([x[self.free], np.zeros(len(self.held))])
        count = 0
        if len(z):
            z, norm, count = self.newton(z, modes, limit, min(max_iterations, 30))
            if norm > limit:
                try:
                    fit = least_squares(lambda v: self.fun(v, modes), z, jac=lambda v: self.jacobian(v, modes),
                                        method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                                        max_nfev=max_iterations)
                    z, count = fit.x, count + fit.njev
                except (np.linalg.LinAlgError, ValueError):
                    pass  # (a Jacobian that is not finite on the way: Newton's point stands, not converged)
            # two more Newton steps while they help: the next solve's conserved quantities are taken here,
            # and a rank decision at a point 1e-9 from rest can miss them (velocities of 1e-10 make the
            # geometry's Jacobian rows nonzero)
            z, _, more = self.newton(z, modes, 0.0, 2)
            count += more
        x, lam, _ = self._parts(z, modes)
        return x, lam, count


def _steady_result(model, p, t, x, lam, held, modes, norm, conserved, iterations, rounds) -> SteadyState:
    pm = np.concatenate([p, modes])
    outputs = dict(zip(model.output_names, map(float, model.outputs_with_modes(t, x, pm))))
    holding = {model.state_names[h.index]: float(v) for h, v in zip(held, lam)}
    kinds = {model.state_names[h.index]: h.kind for h in held}
    eigenvalues, stable = np.zeros(0, complex), None
    if not held:
        A = model.jacobian_with_modes(t, x, pm)
        eigenvalues = Linearization(A, None, None, None, model.state_names, (), ()).eigenvalues()
        stable = _asymptotically_stable(eigenvalues, conserved_directions(A).shape[1])
    return SteadyState(x, model.state_names, outputs, holding, kinds, modes, norm, eigenvalues, stable, conserved,
                       iterations, rounds, t, dict(zip(model.parameter_names, p.tolist())))


# ---------------------------------------------------------------------------------- steady-state sensitivities

def generated_derivative(model, which: str, t: float, x: np.ndarray, pm: np.ndarray, shape) -> np.ndarray:
    """One of the sensitivity library's sparse derivatives ("dfdp": df/dp, "dydxp": dy/d[x, p];
    sensitivity.py) at (t, x, parameters and modes), dense (NaN if it cannot be evaluated there)."""
    library = model.sensitivity_library()
    ffi, d = library.ffi, getattr(library.lib.fbgm_descriptor(), which)
    x, pm = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(pm, dtype=float)
    values = np.zeros(max(d.nnz, 1))
    rc = d.values(float(t), ffi.from_buffer("double[]", x), ffi.from_buffer("double[]", pm),
                  ffi.from_buffer("double[]", values))
    if rc:
        return np.full(shape, np.nan)
    colptr = np.array(ffi.unpack(d.colptr, shape[1] + 1))
    rowind = np.array(ffi.unpack(d.rowind, d.nnz), dtype=int)
    dense = np.zeros(shape)
    dense[rowind, np.repeat(np.arange(shape[1]), np.diff(colptr))] = values[:d.nnz]
    return dense


def _guess_sensitivities(model, guess, p, t, x, directions) -> np.ndarray:
    """d(guess)/dtheta (n_states, n_sens): the model's initial state's (dx0/dp) for a guess that is
    the initial state (None) or sets some states of it (a dict: those rows zero); zero for a guess
    given whole (an array, a SteadyState, a Result)."""
    n = len(model.state_names)
    if guess is not None and not isinstance(guess, dict):
        return np.zeros((n, directions.shape[0]))
    rates = generated_derivative(model, "dx0dp", t, x, p, (n, len(p))) @ directions.T
    for name in guess or ():
        if name in model.state_names:
            rates[model.state_names.index(name)] = 0.0
    return rates


def steady_sensitivities(model, p, t, x, lam, held, modes, directions, kept=None):
    """d(states), d(outputs) and d(holding) of the equilibrium x (holding lam of `held`, `modes`) along
    each row of `directions` (dp/dtheta_k): arrays (n_sens, n_states), (n_sens, n_outputs),
    (n_sens, n_held).  `kept`: d(guess)/dtheta (n_states, n_sens), whose conserved quantities the
    equilibrium keeps (None: zero).  See the module docstring."""
    n, n_p, k = len(x), len(p), directions.shape[0]
    pm = np.concatenate([p, modes])
    problem = _Problem(model, p, t, held, x, modes)  # (its conserved directions: those at the solution)
    free, rows, W = problem.free, problem.rows, problem.W
    A = model.jacobian_with_modes(t, x, pm)
    dfdp = generated_derivative(model, "dfdp", t, x, pm, (n, n_p)) @ directions.T
    by_z, by_p = A[:, free], dfdp.copy()
    for h, value in zip(held, lam):
        if h.kind == "rate" or not value:
            continue  # (a rate's holder direction is a unit vector)
        d2x, d2p = _along_held(model, h.index, t, x, pm, n_p, directions)
        slope_rate = _slope_gradient(model, h, p, t) @ directions.T
        by_z = by_z + value / h.slope * d2x[:, free]
        by_p += value / h.slope * d2p - np.outer(A[:, h.index], slope_rate) * value / h.slope**2
    M = np.vstack([np.hstack([by_z[rows], problem._directions(A)[rows]]),
                   np.hstack([W[free].T, np.zeros((W.shape[1], len(held)))])])
    rhs = np.vstack([-by_p[rows], W.T @ kept if kept is not None else np.zeros((W.shape[1], k))])
    dz = _isolated_solve(M, rhs, [model.state_names[i] for i in free] + [f"holding of {model.state_names[h.index]}"
                                                                         for h in held])
    dx = np.zeros((n, k))
    dx[free] = dz[:len(free)]
    for s in problem.sinks:  # (from their own equations, as settle_sinks; they do not read each other)
        if A[s, s]:
            dx[s] = -(A[s] @ dx + dfdp[s]) / A[s, s]
    n_out = len(model.output_names)
    if n_out:
        dydxp = generated_derivative(model, "dydxp", t, x, pm, (n_out, n + n_p))
        dy = dydxp[:, :n] @ dx + dydxp[:, n:] @ directions.T
    else:
        dy = np.zeros((0, k))
    return dx.T, dy.T, dz[len(free):].T


def _along_held(model, i: int, t, x, pm, n_p: int, directions):
    """d A / dx_i (column j: d^2 f / dx_j dx_i) and d (df/dp directions^T) / dx_i at x: central
    differences of the analytic Jacobians along state i alone (the modes frozen)."""
    step = 1e-6 * max(1.0, abs(x[i]))
    up, down = x.copy(), x.copy()
    up[i] += step
    down[i] -= step
    d2x = (model.jacobian_with_modes(t, up, pm) - model.jacobian_with_modes(t, down, pm)) / (2 * step)
    shape = (len(x), n_p)
    d2p = (generated_derivative(model, "dfdp", t, up, pm, shape)
           - generated_derivative(model, "dfdp", t, down, pm, shape)) / (2 * step)
    return d2x, d2p @ directions.T


def _slope_gradient(model, h: _Held, p: np.ndarray, t: float) -> np.ndarray:
    """d slope / dp of a held C's or I's law at its held value (by every parameter slot)."""
    _, energy, slope = _law_slope(model, h.index)
    values = _law_values(model, slope, energy, h.value, p, t)
    gradient = np.zeros(len(p))
    slots = parameter_slots(model)
    for q in slope.free_symbols:
        if q in slots:
            gradient[slots[q]] = float(sp.diff(slope, q).xreplace(values))
    return gradient


def _isolated_solve(M: np.ndarray, rhs: np.ndarray, unknowns: list[str]) -> np.ndarray:
    """The least-squares solution of M dz = rhs (consistent: the conserved quantities' rows are
    redundant with the rest), equilibrated; a singular M is an equilibrium that is not isolated."""
    if not M.shape[1]:
        return np.zeros((0, rhs.shape[1]))
    if not np.isfinite(M).all() or not np.isfinite(rhs).all():
        raise SteadyStateError("the derivatives cannot be evaluated at the equilibrium (not finite)", math.nan)
    scaled, row_scale, col_scale = equilibrated(M)
    solution, _, rank, singular = np.linalg.lstsq(scaled, row_scale[:, None] * rhs, rcond=1e-12)
    if rank < M.shape[1]:
        _, _, vt = np.linalg.svd(scaled)
        loose = unknowns[int(np.argmax(np.abs(vt[-1])))]
        raise SteadyStateError(f"the equilibrium is not isolated (its Jacobian has rank {rank} of {M.shape[1]}; "
                               f"free most of all: {loose}): it has no sensitivities", math.nan)
    return col_scale[:, None] * solution


def _asymptotically_stable(eigenvalues: np.ndarray, conserved: int) -> bool:
    """Every eigenvalue in the open left half-plane, but for the zeros of the conserved quantities
    (the `conserved` eigenvalues nearest zero)."""
    if not eigenvalues.size:
        return True
    rest = eigenvalues[np.argsort(np.abs(eigenvalues))[conserved:]]
    scale = float(np.max(np.abs(eigenvalues)))
    return bool(np.all(rest.real < -1e-12 * scale)) if rest.size else True
