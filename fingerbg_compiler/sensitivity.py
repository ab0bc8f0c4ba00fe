"""The derivatives behind forward sensitivities: what the runtime needs besides df/dx.

For a direction v in parameter space (dp/dtheta of one sensitivity parameter theta) the state
sensitivity s = dx/dtheta obeys

    ds/dt = df/dx s + df/dp v,        s(t0) = dx0/dp v,

and the output sensitivity is dy/dtheta = dg/dx s + dg/dp v.  At a switch of surface g_k at time
tau the state is continuous but f may jump (f- before, f+ after); then

    s+ = s- + (f- - f+) dtau/dtheta,  dtau/dtheta = -(dg_k/dx s- + dg_k/dp v) / (dg_k/dx f- + dg_k/dt).

So four sparse matrices are generated, each like the Jacobian (`jacobian.derive_matrix`: forward
differentiation along the straight-line program, nonzero pattern exact, compressed columns):

    parameters   df/dp          n_states  x n_params
    initial      dx0/dp         n_states  x n_params
    outputs      dg/d[x, p]     n_outputs x (n_states + n_params)
    roots        dgk/d[x, p, t] n_modes   x (n_states + n_params + 1)

The columns are the slots of the parameter vector p that `columns` names (default: every
parameter, then every top-level input: n_params counts both, as in the runtime), so the inputs'
columns are df/du.
"""
from __future__ import annotations

from dataclasses import dataclass

from .equations import StateEquations
from .jacobian import DerivativeMatrix, derive_matrix


@dataclass(frozen=True)
class SensitivityMatrices:
    """The generated derivatives of one model (see the module docstring for their shapes)."""

    parameters: DerivativeMatrix
    initial: DerivativeMatrix
    outputs: DerivativeMatrix
    roots: DerivativeMatrix


def parameter_slots(equations: StateEquations) -> list:
    """(symbol, name) of each slot of p before the modes: the parameters, then the top-level inputs."""
    return [(p.symbol, p.name) for p in equations.parameters] + [(u.symbol, u.name) for u in equations.inputs]


def parameter_jacobian(equations: StateEquations, columns=None) -> DerivativeMatrix:
    """df/dp for the slots `columns` of p (indices; default: every parameter and input)."""
    slots = parameter_slots(equations)
    chosen = slots if columns is None else [slots[j] for j in columns]
    return derive_matrix(equations.assignments, equations.derivatives, [s for s, _ in chosen],
                         [n for _, n in chosen], "p")


def derive_sensitivity_matrices(equations: StateEquations) -> SensitivityMatrices:
    states = [(s.symbol, s.name) for s in equations.states]
    params = parameter_slots(equations)
    time = [(equations.time, "t")]

    def matrix(assignments, expressions, seeds, tag):
        return derive_matrix(assignments, expressions, [s for s, _ in seeds], [n for _, n in seeds], tag)

    return SensitivityMatrices(
        parameter_jacobian(equations),
        matrix((), [s.initial for s in equations.states], params, "i"),
        matrix(equations.output_assignments, [o.expr for o in equations.outputs], states + params, "y"),
        matrix(equations.root_assignments, equations.roots, states + params + time, "g"),
    )
