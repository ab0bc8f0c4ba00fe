"""Progress and Ctrl-C for one compiled simulation.

The integration stays in C (fbg_simulate in csrc/fbg_runtime.c).  After each output row the
runtime looks at a monotonic clock and, once `INTERVAL` seconds have passed since its last call,
calls back into Python (`fbg_options.progress`), and at the last output time if it has before: a
short run makes no call into Python.  The
callback moves a tqdm bar, shown only once the run has taken `AUTO_BAR_AFTER` seconds unless the
caller asked for it from the start, so short runs show nothing.

Ctrl-C: while C runs, Python's SIGINT handler only marks the signal pending; the main thread runs
it when it next executes Python code, which during the run is this callback.  The handler's
KeyboardInterrupt then leaves the callback, cffi hands it to `on_error`, which returns 1, and the
runtime stops with FBG_ERR_INTERRUPTED, the rows written so far kept.  No signal handler is
replaced, so a program's own SIGINT handler keeps its meaning (one that does not raise does not
stop the run), and in other threads, where Python runs no signal handlers, nothing changes.
"""

from __future__ import annotations

import contextlib
import functools
import sys
import time
import warnings

INTERVAL = 0.25  # least seconds of wall-clock time between two callbacks
AUTO_BAR_AFTER = 2.0  # progress=None: a bar once a run has taken this long
SIGNATURE = "int(void *, double, double, long)"  # fbg_progress_fn (csrc/fbg_runtime.h)


def checked_progress(progress) -> bool | None:
    """simulate()'s `progress` argument: None (automatic), True or False."""
    if progress is not None and progress is not True and progress is not False:
        from .simulation import ArgumentError

        raise ArgumentError(f"progress must be None (a bar for runs over {AUTO_BAR_AFTER:g} s), True or False, "
                            f"got {progress!r}")
    return progress


@functools.lru_cache(maxsize=None)
def trampoline(ffi):
    """The C callback, one per FFI, that passes each call on to the RunProgress whose handle is its
    `user` argument (a callback made per run would cost a short run more than all the rest)."""

    def dispatch(user, t: float, t_end: float, steps: int) -> int:
        ffi.from_handle(user).update(t, steps)
        return 0

    def on_error(exc_type, exc, traceback) -> int:
        return 1 if issubclass(exc_type, KeyboardInterrupt) else 0  # stop for Ctrl-C only

    return ffi.callback(SIGNATURE, dispatch, error=1, onerror=on_error)


class RunProgress:
    """The bar of one fbg_simulate call: `callback` and `handle` go to fbg_options.progress and
    progress_user."""

    def __init__(self, ffi, show: bool | None, t0: float, t_end: float) -> None:
        self.callback, self.handle = trampoline(ffi), ffi.new_handle(self)
        self.start(show, t0, t_end)

    def start(self, show: bool | None, t0: float, t_end: float) -> None:
        """Watch a run from now (a watch serves one run after the other: model._Caller keeps one)."""
        self.t0, self.t_end = t0, t_end
        self.started = time.monotonic()
        self.show_after = 0.0 if show else AUTO_BAR_AFTER
        self.warn_missing = bool(show)
        self.bar = None  # None: not yet shown, False: none to show
        if show:
            self._open_bar()

    def _open_bar(self) -> None:
        from .ensemble import MissingDependency, require

        try:
            tqdm = require("tqdm", "the progress bar of simulate").tqdm
        except MissingDependency as missing:
            if self.warn_missing:
                warnings.warn(f"{missing}; simulate runs without it (Ctrl-C still stops it)", stacklevel=5)
            self.bar = False
            return
        self.bar = tqdm(total=self.t_end - self.t0, unit="s", unit_scale=True, desc="simulate", leave=False)

    def update(self, t: float, steps: int) -> None:
        try:
            if self.bar is None and time.monotonic() - self.started >= self.show_after:
                self._open_bar()
            if self.bar:
                self.bar.set_postfix(steps=steps, refresh=False)
                self.bar.update(t - self.t0 - self.bar.n)
        except Exception:  # a broken bar is no reason to stop the run: go on without it
            self.bar = False

    def close(self) -> None:
        if self.bar:
            self.bar.close()
        self.bar = False


# --------------------------------------------------------------------------- compile()'s stages
# A large model (the 3-D finger: elaboration, sympy and the C compiler take tens of seconds)
# shows which stage it is in; a small one, or one loaded from the cache, shows nothing.

COMPILE_STAGES = ("parse", "elaborate", "flatten", "vectors", "bond graph", "causality", "equations",
                  "C code", "C compile", "model info")


class CompileProgress:
    """The stages of one `compile()`: `with stages("parse"): ...`.  `show` None: a tqdm bar once
    the compile has taken `AUTO_BAR_AFTER` seconds (opened at the next stage), True: from the
    start (a line per stage on standard error when tqdm is missing), False: none.  `times` holds
    the seconds of each stage run, in order."""

    def __init__(self, show: bool | None, name: str) -> None:
        self.show, self.name = show, name
        self.started = time.monotonic()
        self.times: dict[str, float] = {}
        self.bar = None  # None: not yet shown, False: none to show

    @contextlib.contextmanager
    def __call__(self, stage: str):
        if self.bar is None and self.show is not False and (
                self.show or time.monotonic() - self.started >= AUTO_BAR_AFTER):
            self._open_bar()
        if self.bar:  # (drawn at every stage: there are ten; a stage skipped was kept in this process)
            self.bar.n = COMPILE_STAGES.index(stage)
            self.bar.set_description_str(f"compile {self.name}: {stage}")
        start = time.monotonic()
        yield
        self.times[stage] = time.monotonic() - start
        if self.bar is False and self.show:
            print(f"compile {self.name}: {stage} {self.times[stage]:.2f} s", file=sys.stderr)

    def _open_bar(self) -> None:
        from .ensemble import MissingDependency, require

        try:
            tqdm = require("tqdm", "the progress bar of compile").tqdm
        except MissingDependency:
            self.bar = False
            return
        self.bar = tqdm(total=len(COMPILE_STAGES), unit="stage", leave=False, bar_format="{desc} [{n}/{total} "
                        "stages, {elapsed}]")

    def close(self) -> None:
        if self.bar:
            self.bar.close()


def no_stages(stage: str):
    """What `_analysed` uses when nobody watches: each stage in a context that does nothing."""
    return contextlib.nullcontext()
