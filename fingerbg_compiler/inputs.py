"""Run-time values of a model's top-level inputs (`input u = 0 [V]` at the top level of a model file).

`simulate(..., inputs={...})` takes, for each input by name:

* a number: the input is that constant;
* `(t, values)`: a table on a time grid, linear between its points;
* `(t, values, "zoh")` or `InputSignal(t, values, interpolation="zoh")`: held (zero-order hold,
  right-continuous: values[k] on [t[k], t[k+1])); `"linear"` is the default.

Before the first time of a table the input is its first value, after the last its last value.
An input not given keeps its default (the expression of its declaration).  The tables are evaluated
in C by the runtime (csrc/fbg_inputs.c), which stops the integrator at every breakpoint inside the
run and restarts it there, so a jump or a kink is never inside a step; the reference
(`reference.py`) does the same with `InputFeed`.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from .simulation import ArgumentError, brief

INTERPOLATIONS = ("linear", "zoh")


@dataclass(frozen=True)
class InputSignal:
    """A tabulated input: `values[k]` at `t[k]` (t strictly increasing), linear or held between them."""

    t: object
    values: object
    interpolation: str = "linear"


@dataclass(frozen=True)
class InputTable:
    """A checked table: float arrays of equal length >= 1, t strictly increasing, all finite."""

    t: np.ndarray
    values: np.ndarray
    hold: bool  # zero-order hold; else linear


def input_values(input_names: tuple, inputs) -> list:
    """For each input (in the model's order): None (its default), a float (a constant) or an
    InputTable, from simulate's `inputs` argument (ArgumentError naming the input otherwise)."""
    if inputs is None:
        return [None] * len(input_names)
    if not isinstance(inputs, dict):
        raise ArgumentError(f"inputs must be a dict of input names to signals, got {brief(inputs)}")
    for name in inputs:
        if name not in input_names:
            known = ", ".join(input_names) if input_names else "none (declare one with `input name = default` at the top level)"
            raise ArgumentError(f"inputs: unknown input {name!r}; the model's inputs are: {known}")
    return [_signal(f"inputs[{name!r}]", inputs[name]) if name in inputs else None for name in input_names]


def _signal(what: str, value):
    if isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
        number = float(value)
        if not math.isfinite(number):
            raise ArgumentError(f"{what} must be finite, got {number}")
        return number
    if isinstance(value, InputSignal):
        t, v, interpolation = value.t, value.values, value.interpolation
    elif isinstance(value, tuple) and len(value) in (2, 3):
        t, v, interpolation = (*value, "linear") if len(value) == 2 else value
    else:
        raise ArgumentError(f"{what} must be a number, (t, values), (t, values, interpolation) or an InputSignal, "
                            f"got {brief(value)}")
    if interpolation not in INTERPOLATIONS:
        raise ArgumentError(f"{what}: interpolation must be one of {', '.join(map(repr, INTERPOLATIONS))}, "
                            f"got {brief(interpolation)}")
    try:
        t = np.array(t, dtype=float)
        v = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentError(f"{what}: the times and the values must be arrays of numbers") from None
    if t.ndim != 1 or v.ndim != 1 or t.size == 0:
        raise ArgumentError(f"{what}: the times and the values must be 1-D arrays with at least one entry, "
                            f"got shapes {t.shape} and {v.shape}")
    if t.size != v.size:
        raise ArgumentError(f"{what}: {t.size} times but {v.size} values")
    for label, array in (("time", t), ("value", v)):
        bad = np.flatnonzero(~np.isfinite(array))
        if bad.size:
            raise ArgumentError(f"{what}: {label} {bad[0]} is not finite ({float(array[bad[0]])})")
    steps = np.flatnonzero(np.diff(t) <= 0)
    if steps.size:
        k = steps[0] + 1
        raise ArgumentError(f"{what}: the times must be strictly increasing; t[{k}] = {float(t[k])!r} follows "
                            f"t[{k - 1}] = {float(t[k - 1])!r}")
    return InputTable(t, v, interpolation == "zoh")


class InputFeed:
    """The reference's twin of csrc/fbg_inputs.c: the piece between two breakpoints the run is in, and
    the inputs' values by that piece's formula (so that the end of a piece sees its own formula)."""

    def __init__(self, tables: list, first: int) -> None:
        self.tables = [(j, tab) for j, tab in enumerate(tables) if isinstance(tab, InputTable)]
        self.first = first
        self.segments: dict[int, int] = {}
        self.piece_end = math.inf

    def piece(self, t: float) -> None:
        """The piece that starts at t (a breakpoint at t starts it)."""
        self.piece_end = math.inf
        for j, tab in self.tables:
            k = bisect.bisect_right(tab.t, t) - 1
            self.segments[j] = k
            if k + 1 < tab.t.size:
                self.piece_end = min(self.piece_end, float(tab.t[k + 1]))

    def write(self, t: float, p: list) -> None:
        for j, tab in self.tables:
            k = self.segments[j]
            if k < 0:
                value = tab.values[0]
            elif k + 1 >= tab.t.size or tab.hold:
                value = tab.values[k]
            else:
                value = tab.values[k] + (tab.values[k + 1] - tab.values[k]) * ((t - tab.t[k]) / (tab.t[k + 1] - tab.t[k]))
            p[self.first + j] = float(value)
