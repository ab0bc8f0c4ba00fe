"""Diagnostics: every user-facing error names a place in a model file.

A `Location` is a span in a source file; a `ModelError` carries one or more
`Diagnostic`s and formats them the way compilers do::

    models/x.bg:12:5: error: unknown element kind 'Cx'
        Cx spring(stiffness = k)
        ^~
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Location:
    """A place in a source file: file, line and column (from 1), the end column on that line if
    known, and the source line itself for the excerpt."""

    file: str
    line: int
    column: int
    end_column: int | None = None
    source_line: str = field(default="", repr=False, compare=False)
    # The chain of submodel instances this text was instantiated through, innermost first:
    # ((instance name, definition name, where the instance is declared), ...).
    instances: tuple = field(default=(), repr=False, compare=False)

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}"

    def excerpt(self) -> str:
        """The source line with a caret under the offending text."""
        if not self.source_line:
            return ""
        text = self.source_line.rstrip("\r\n").expandtabs(1)
        width = 1
        if self.end_column is not None and self.end_column > self.column:
            width = self.end_column - self.column
        return f"    {text}\n    {' ' * (self.column - 1)}^{'~' * (width - 1)}"


@dataclass(frozen=True)
class Diagnostic:
    """One message of a ModelError: what is wrong, where, and notes pointing at related places."""

    message: str
    location: Location | None = None
    severity: str = "error"
    notes: tuple[tuple[str, Location | None], ...] = ()

    def format(self) -> str:
        """The message as compilers print it: `file:line:col: error: ...`, the excerpt, then the notes."""
        head = f"{self.location}: " if self.location else ""
        lines = [f"{head}{self.severity}: {self.message}"]
        if self.location and self.location.excerpt():
            lines.append(self.location.excerpt())
        for name, definition, loc in (self.location.instances if self.location else ()):
            lines.append(f"{loc}: note: in instance '{name}' of {definition}")
            if loc.excerpt():
                lines.append(loc.excerpt())
        for note, loc in self.notes:
            where = f"{loc}: " if loc else ""
            lines.append(f"{where}note: {note}")
            if loc and loc.excerpt():
                lines.append(loc.excerpt())
        return "\n".join(lines)


class FingerbgError(Exception):
    """Base of every error this package raises on purpose."""


@dataclass
class ModelError(FingerbgError):
    """One or more errors in a model file."""

    diagnostics: list[Diagnostic] = field(default_factory=list)

    def __init__(self, message_or_diagnostics: str | list[Diagnostic], location: Location | None = None,
                 notes: tuple | list = ()) -> None:
        if isinstance(message_or_diagnostics, str):
            self.diagnostics = [Diagnostic(message_or_diagnostics, location, notes=tuple(notes))]
        else:
            self.diagnostics = list(message_or_diagnostics)
        super().__init__(str(self))

    def __str__(self) -> str:
        return "\n".join(d.format() for d in self.diagnostics)


class ErrorCollector:
    """Gathers diagnostics of one stage so the user sees all of them at once."""

    def __init__(self) -> None:
        self.diagnostics: list[Diagnostic] = []

    def error(self, message: str, location: Location | None = None, notes: tuple | list = ()) -> None:
        """Record one error (the stage goes on, to report the others too)."""
        self.diagnostics.append(Diagnostic(message, location, notes=tuple(notes)))

    def raise_if_any(self) -> None:
        """Raise one ModelError with every error recorded, if there are any."""
        if self.diagnostics:
            raise ModelError(self.diagnostics)


class SimulationError(FingerbgError):
    """The integrator failed; carries the solver flag, the time reached and the partial result."""

    def __init__(self, message: str, flag: int, flag_name: str, t_reached: float, result: object = None) -> None:
        self.flag = flag
        self.flag_name = flag_name
        self.t_reached = t_reached  # where the integrator stopped; `result` holds the rows written before
        self.result = result
        self.cause = message
        super().__init__(f"error: simulation failed at t = {t_reached:.9g}: {flag_name}: {message}")

    def __reduce__(self):
        # (an error from a process worker of simulate_many comes back as itself, with its partial result)
        return type(self)._rebuilt, (self.cause, self.flag, self.flag_name, self.t_reached, self.result,
                                     self.__dict__)

    @classmethod
    def _rebuilt(cls, message, flag, flag_name, t_reached, result, state):
        error = SimulationError.__new__(cls)
        SimulationError.__init__(error, message, flag, flag_name, t_reached, result)
        error.__dict__.update(state)
        return error


class BuildError(FingerbgError):
    """The C compiler or the loader failed on generated code (a bug or a broken toolchain)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a simulation or an ensemble; `.result` holds what was finished: for
    `simulate_many`, an Ensemble whose unfinished runs are marked cancelled."""

    def __init__(self, message: str, result=None) -> None:
        super().__init__(message)
        self.result = result
