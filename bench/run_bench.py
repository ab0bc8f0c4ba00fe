"""The benchmark (issue 6, section 3): every simulator side by side in one run, one report.

Models: the examples (models/examples/*.bg, t = 0..10 s), the finger models (planar and 3-D,
scenario 1: EDC 4 N + EIP 3 N ramped over 0.2 s, t = 0..1 s) and the chain family (the model text
of bench/chain.py's `chain_model(N)`, t = 0..0.1 s).  Each model, with the same tolerances
(rtol 1e-6, atol 1e-8) and output grid on every simulator:

* our C path with each linear solver (auto, dense, KLU and band with the analytic Jacobian, dense
  with CVODE's own finite-difference Jacobian), its cold compile (empty cache; wall and CPU, the C
  compiler included) and warm compile, and Model.profile (cost of one RHS and Jacobian evaluation,
  where the time goes);
* the pure-Python reference (scikits.odes CVODE with the Python right-hand side) and scipy's
  solve_ivp BDF with the lambdified right-hand side and Jacobian, over a shorter span on the large
  models (`Case.slow_t_end`), each compared with the C path on that same span;
* CasADi's cvodes integrator (jit off and on) and JiTCODE on the same equations (bench/foreign.py).
  They have no exact switching: a model with switching surfaces is given to them smoothed,
  `option switching = smooth(w)` with w chosen per model (`Case.width`, the report says why), and
  our C path runs the same smoothed model as the row they are compared with.

Every answer is checked against a tight solution (rtol 1e-10, atol 1e-12) of the same model
(exact or smoothed) by the C path; the error is in units of the requested tolerance.  Wall times
are medians of repeats (as many as fit a per-row budget); CPU times are recorded too, the machine
may be shared.  A "Targets" section compares the 3-D finger's numbers with the issue's targets.
Writes bench/results/bench.md and bench.json.  Benchmarks only: nothing here is asserted.

    python bench/run_bench.py [--quick] [--only NAME[,NAME...]] [--chain N,N,...] [--no-foreign]
                              [--deadline SECONDS] [--out DIR]
    python bench/run_bench.py --render bench/results/bench.json     (bench.md again from the numbers)

--only keeps the models whose family or file name contains one of the words (examples, finger,
chain, index_finger.bg, ...); --only mujoco, --only bgt run only those benches (bench/mujoco_finger.py,
bench/bgt_chain.py; without --only they run after this one); --quick is for development: fewer
repeats, spans cut to a fifth.
A full run takes about 27 minutes on the 2-core machine (10 of them JiTCODE builds that run into
their deadline); `--quick --only finger` about 9.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import platform
import resource
import shutil
import signal
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import fingerbg_compiler as fb
from fingerbg_compiler.simulation import time_grid

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))
import foreign  # noqa: E402  (bench/foreign.py: optional CasADi and JiTCODE)

ROOT = BENCH.parent
OUT = BENCH / "results"
RTOL, ATOL = 1e-6, 1e-8
TIGHT = {"rtol": 1e-10, "atol": 1e-12}
MAX_STEPS = 10**7
SCENARIO_1 = {"F_EDC": 4.0, "F_EIP": 3.0, "t_ramp": 0.2}  # models/finger/scenarios/scenario1_extensors.py
FINGER_OUTPUTS = ("theta_MCP", "theta_PIP", "theta_DIP")
C_SOLVERS = [("C, auto", "auto"), ("C, dense, analytic J", "dense"), ("C, KLU, analytic J", "klu"),
             ("C, band, analytic J", "band"), ("C, dense, CVODE FD J", "dense-fd")]
BASE = "C, auto"  # every ratio is against this row (same model variant, same span): simulate() as a user calls it
# simulate() without invariant-driven refinement, on the models whose runs refine (the fingers): the row the
# tools that do not refine (the Python reference, scipy, CasADi, JiTCODE) are compared with, like for like
PLAIN = "C, auto, refine=False"
# benches of their own, run after this one (each writes its own report): --only mujoco / --only bgt runs one alone
EXTRAS = {"mujoco": "mujoco_finger", "bgt": "bgt_chain"}


@dataclass
class Settings:
    repeats: int = 21         # at most, for the fast simulators (C, CasADi)
    slow_repeats: int = 3     # at most, for the Python simulators and JiTCODE
    budget: float = 10.0      # seconds of repeats per row (at least one run)
    span_scale: float = 1.0   # --quick: shorter spans
    foreign: bool = True
    deadline: float = 150.0   # seconds for a foreign tool's build and timed runs (in_child)


@dataclass
class Case:
    family: str
    name: str
    source: object                    # a model file (Path) or model text with absolute imports
    t_end: float
    dt: float
    params: dict = field(default_factory=dict)
    slow_t_end: dict = field(default_factory=dict)  # "cvode", "scipy", "jitcode" -> shorter span [s]
    width: float | None = None        # smoothing width for the foreign tools, if the model switches
    width_note: str = ""
    outputs: tuple = ()               # outputs whose change under smoothing is reported


# ---------------------------------------------------------------------------------------------
# the models


WIDTH = 1e-6  # the smoothing width of every model with switching surfaces; per model, why it is small there
EXAMPLE_WIDTHS = {
    "rlc_series.bg": "the switch is the voltage step in time at t_on = 0.1 s: w = 1e-6 s against the circuit's "
                     "time scale sqrt(LC) = 0.1 s",
    "sliding_on_surface.bg": "switches in newtons (contact force, F0 = 1 N) and in t/t_turn (t_turn = 0.5 s): "
                             "w = 1e-6 N, and 5e-7 s in time",
    "muscle_twitch.bg": "switches in metres (tendon and fibre lengths ~0.1 m) and dimensionless (activation ramps "
                        "over 10 ms, fibre strain): w = 1e-6",
    "string_over_hooks.bg": "switches in metres (string slack); the foreign tools skip it anyway (algebraic loop)",
}
FINGER_WIDTH = (WIDTH, "the finger's switches are in metres (tendon slack: stretches ~1e-4 m, initial slack "
                      "1e-5 m; node gaps) and newtons (contact forces, drives 0.05-4 N), and dimensionless "
                      "(the force ramp t/t_ramp, the MTUs' activation ramps): w = 1e-6 m, N")
CHAIN_WIDTH = (WIDTH, "the chain's switches (string slack in metres, the ramped pull of ~1 N, friction) "
                     "against w = 1e-6 m, N")


def example_cases() -> list[Case]:
    cases = []
    for path in sorted((ROOT / "models" / "examples").glob("*.bg")):
        note = EXAMPLE_WIDTHS.get(path.name)
        cases.append(Case("examples", path.name, path, 10.0, 0.01, width=WIDTH if note else None,
                          width_note=note or ""))
    return cases


def finger_cases() -> list[Case]:
    folder = ROOT / "models" / "finger"
    return [Case("finger", "index_finger_planar.bg", folder / "index_finger_planar.bg", 1.0, 1e-3, SCENARIO_1,
                 {"cvode": 1.0, "scipy": 0.01, "jitcode": 0.2}, *FINGER_WIDTH, FINGER_OUTPUTS),
            Case("finger", "index_finger.bg", folder / "index_finger.bg", 1.0, 1e-3, SCENARIO_1,
                 {"cvode": 1.0, "scipy": 0.01, "jitcode": 0.01}, *FINGER_WIDTH, FINGER_OUTPUTS)]


def chain_cases(sizes) -> tuple[list[Case], str | None]:
    """The chain family from bench/chain.py's model-text function, if it has one."""
    try:
        import chain
    except Exception as exc:  # the chain generator is developed elsewhere: its absence is a result
        return [], f"bench/chain.py not importable ({type(exc).__name__}: {exc})"
    make = getattr(chain, "chain_model", None)
    if make is None:
        return [], "bench/chain.py has no chain_model(n)"
    cases = []
    for n in sizes:
        slow = {} if n <= 4 else {"cvode": 0.02, "scipy": 0.01, "jitcode": 0.02}
        if n > 1:
            slow.setdefault("scipy", 0.02)
        cases.append(Case("chain", f"chain N={n}", make(n), 0.1, 1e-3, slow_t_end=slow, width=CHAIN_WIDTH[0],
                          width_note=CHAIN_WIDTH[1]))
    return cases, None


# ---------------------------------------------------------------------------------------------
# measuring


def cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed(fn, repeats: int, budget: float):
    """Median wall and CPU time of `fn()` over up to `repeats` runs, as many as fit `budget` seconds
    (at least one); returns (timing, the last result)."""
    walls, cpus, start = [], [], time.perf_counter()
    while True:
        c = cpu_seconds()
        w = time.perf_counter()  # the wall clock inside the CPU one: it does not time getrusage
        result = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(cpu_seconds() - c)
        if len(walls) >= repeats or time.perf_counter() - start > budget:
            break
    return {"seconds": statistics.median(walls), "cpu_seconds": statistics.median(cpus), "repeats": len(walls)}, result


def in_child(fn, seconds: float):
    """`fn()` in a forked child process of its own process group, within `seconds`; returns
    ("ok", value) or ("failed", why).  The group is killed afterwards, so a foreign tool's compiler
    (gcc under setuptools, under JiTCODE) cannot outlive a timeout."""
    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)

    def child():
        os.setpgid(0, 0)
        try:
            send.send(("ok", fn()))
        except BaseException as exc:  # setuptools turns a compiler error into SystemExit
            send.send(("failed", _failure(exc)))

    process = ctx.Process(target=child)
    process.start()
    with contextlib.suppress(OSError):
        os.setpgid(process.pid, process.pid)
    try:
        outcome = receive.recv() if receive.poll(seconds) else ("failed", f"failed: took more than {seconds:g} s")
    except EOFError:
        outcome = ("failed", f"failed: the process died (exit code {process.exitcode})")
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(process.pid, signal.SIGKILL)
    process.join()
    return outcome


def error(states, tight) -> float:
    """Largest difference from the tight solution in units of the requested tolerance,
    |x - x_tight| / (rtol max|x_tight| + atol) over states and times (1 = the tolerance asked for;
    a plain relative error is meaningless for states that stay near zero)."""
    tight = np.asarray(tight)
    scale = RTOL * np.max(np.abs(tight), axis=0) + ATOL
    return float(np.max(np.abs(np.asarray(states) - tight) / scale))


def compile_cold(source) -> tuple:
    """Compile with the run's empty cache (cold: parse, equations, C, the C compiler), then again
    in the same process (warm: the library from the cache)."""
    w, c = time.perf_counter(), cpu_seconds()
    model = fb.compile(source)
    cold = {"wall": time.perf_counter() - w, "cpu": cpu_seconds() - c,
            "c_compiler": model.library.build_seconds, "cache_hit": model.library.from_cache}
    w = time.perf_counter()
    fb.compile(source)
    cold["warm"] = time.perf_counter() - w
    return model, cold


def _failure(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines() or [""]
    return f"failed: {type(exc).__name__}: {lines[-1][:160]}"


class Runs:
    """The rows of one model: each a simulator on one variant (exact, smoothed) over one span."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.rows: list[dict] = []

    def add(self, label, variant, t_end, run, tight, repeats, compile_seconds=None) -> dict:
        """Time `run()` (-> (states, stats)) and check it against `tight`."""
        try:
            timing, (states, stats) = timed(run, repeats, self.settings.budget)
        except Exception as exc:  # a simulator's failure is a result, not a crash of the benchmark
            return self.record(label, variant, t_end, None, _failure(exc), None, tight, compile_seconds)
        return self.record(label, variant, t_end, timing, states, stats, tight, compile_seconds)

    def record(self, label, variant, t_end, timing, states, stats, tight, compile_seconds=None, extra=None) -> dict:
        """A row from a timing and the answer (`timing` None: `states` is why it failed)."""
        row = {"simulator": label, "variant": variant, "t_end": t_end, "compile_seconds": compile_seconds,
               **(extra or {})}
        if timing is None:
            row["note"] = states
        else:
            bad = ~np.all(np.isfinite(np.asarray(states)), axis=1)
            if bad.any():  # a tool that returns NaN without an error has failed all the same
                row["note"] = f"failed: non-finite states from output time {int(np.argmax(bad))} of {len(bad)} on"
            else:
                row.update(timing, steps=stats.get("steps"), rhs_evals=stats.get("rhs_evals"),
                           jac_evals=stats.get("jac_evals"),
                           solver=stats.get("linear_solver", stats.get("solver")), error=error(states, tight))
        self.rows.append(row)
        print(f"    {variant}, {label}, t = 0..{t_end:g}: {row.get('seconds', row.get('note'))}", flush=True)
        return row

    def skip(self, label, variant, note, t_end=None) -> None:
        self.rows.append({"simulator": label, "variant": variant, "t_end": t_end, "note": note})
        print(f"    {variant}, {label}: {note}", flush=True)

    def find(self, label, variant, t_end) -> dict | None:
        return next((r for r in self.rows if r["simulator"] == label and r["variant"] == variant
                     and r["t_end"] == t_end), None)

    def ratios(self) -> None:
        for r in self.rows:
            r["base"] = BASE  # (our C rows refine as simulate() does; the other tools do not)
            if not r["simulator"].startswith("C, ") and self.find(PLAIN, r["variant"], r["t_end"]) is not None:
                r["base"] = PLAIN
            base = self.find(r["base"], r["variant"], r["t_end"])
            ok = base and base.get("seconds") and r.get("seconds") is not None
            r["ratio"] = r["seconds"] / base["seconds"] if ok else None
            r["cpu_ratio"] = r["cpu_seconds"] / base["cpu_seconds"] if ok and base["cpu_seconds"] > 0 else None


def c_run(model, grid, params, solver, refine=None):
    def run():
        r = model.simulate(t_eval=grid, params=params, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS,
                           linear_solver=solver, refine=refine)
        return r.states, r.stats
    return run


FOREIGN = [  # label, tool, fast (C speed: full span, many repeats), builder(eq, x0, p, times, workdir)
    ("CasADi cvodes (SX, jit off)", "casadi", True,
     lambda eq, x0, p, times, wd: foreign.casadi_cvodes(eq, x0, p, times, RTOL, ATOL, MAX_STEPS, jit=False)),
    ("CasADi cvodes (SX, jit on)", "casadi", True,
     lambda eq, x0, p, times, wd: foreign.casadi_cvodes(eq, x0, p, times, RTOL, ATOL, MAX_STEPS, jit=True,
                                                        workdir=wd)),
    ("JiTCODE LSODA (substituted)", "jitcode", False,
     lambda eq, x0, p, times, wd: foreign.jitcode_ode(eq, x0, p, times, RTOL, ATOL, MAX_STEPS, "LSODA", workdir=wd)),
]


def bench_case(case: Case, settings: Settings, installed: dict, workdir: str) -> dict:
    s = settings
    print(f"--- {case.name}", flush=True)
    model, cold = compile_cold(case.source)
    eq = model.equations
    params = {k: v for k, v in case.params.items() if k in model.parameter_names}
    times = time_grid(case.t_end * s.span_scale, case.dt)
    runs = Runs(s)
    refines = model.refinement_levels(None, 3, False) > 0  # (simulate's default on this model)

    def span(t_end):
        """The output times up to t_end (scaled as the whole run): a prefix of the grid, so the tight
        solution on it is a prefix of the tight solution."""
        return times[:min(len(times), int(round(t_end * s.span_scale / case.dt)) + 1)]

    def with_base(variant, sim, grid, tight):
        """`C, auto` on this variant over this span, the row the others on it are compared with."""
        if runs.find(BASE, variant, float(grid[-1])) is None:
            runs.add(BASE, variant, float(grid[-1]), c_run(sim, grid, params, "auto"), tight[:len(grid)], s.repeats)
        if refines and runs.find(PLAIN, variant, float(grid[-1])) is None:
            runs.add(PLAIN, variant, float(grid[-1]), c_run(sim, grid, params, "auto", refine=False), tight[:len(grid)],
                     s.repeats)

    tight = model.simulate(t_eval=times, params=params, **TIGHT, max_steps=MAX_STEPS)
    full = float(times[-1])
    for label, solver in C_SOLVERS:
        runs.add(label, "exact", full, c_run(model, times, params, solver), tight.states, s.repeats,
                 cold["wall"] if solver == "auto" else None)
    with_base("exact", model, times, tight.states)  # (the refine=False row beside C, auto)

    for method, label in (("cvode", "Python ref (scikits.odes CVODE)"), ("scipy", "Python ref (scipy BDF)")):
        w = time.perf_counter()
        ref = model.reference(method)
        setup = time.perf_counter() - w
        grid = span(case.slow_t_end.get(method, case.t_end))
        with_base("exact", model, grid, tight.states)

        def run(ref=ref, grid=grid):
            r = ref.simulate(t_eval=grid, params=params, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS)
            return r.states, r.stats
        runs.add(label, "exact", float(grid[-1]), run, tight.states[:len(grid)], s.slow_repeats, setup)

    try:
        profile = model.profile(t_end=full, dt=case.dt, params=params, rtol=RTOL, atol=ATOL, max_steps=MAX_STEPS)
    except Exception as exc:
        profile = {"note": _failure(exc)}

    out = {"family": case.family, "model": case.name, "source": str(case.source.relative_to(ROOT))
           if isinstance(case.source, Path) and case.source.is_relative_to(ROOT) else case.name,
           "states": len(model.state_names), "jacobian_nnz": eq.jacobian.nnz, "surfaces": len(eq.surfaces),
           "t_end": full, "dt": case.dt, "params": params, "compile": cold, "profile": profile, "smoothing": None}

    # the foreign tools: on the model itself, or on the smoothed model next to our C path on it
    if s.foreign:
        target, variant, target_tight, reason = model, "exact", tight, foreign.loop_reason(eq)
        if eq.surfaces and reason is None:
            if case.width is None:
                reason = foreign.skip_reason(eq) + "; no smoothing width chosen for this model"
            else:
                variant = f"smoothed w={case.width:g}"
                target, target_cold = compile_cold(foreign.smoothed_text(case.source, case.width))
                target_tight = target.simulate(t_eval=times, params=params, **TIGHT, max_steps=MAX_STEPS)
                out["smoothing"] = {
                    "width": case.width, "why": case.width_note, "compile": target_cold,
                    "surfaces_left": len(target.equations.surfaces),
                    "error_vs_exact": error(target_tight.states, tight.states),
                    "outputs_max_abs_change": {o: float(np.max(np.abs(target_tight[o] - tight[o])))
                                               for o in case.outputs if o in tight}}
                runs.add(BASE, variant, full, c_run(target, times, params, "auto"), target_tight.states, s.repeats,
                         target_cold["wall"])
                with_base(variant, target, times, target_tight.states)
                reason = foreign.skip_reason(target.equations)
        p = target.parameter_vector(params)
        x0 = target.initial_state(p)
        for label, tool, fast, build in FOREIGN:
            grid = times if fast else span(case.slow_t_end.get(tool, case.t_end))
            why = reason
            if why is None and not installed[tool]:
                why = "not installed"
            if why is None and tool == "jitcode":
                size = foreign.jitcode_size(target.equations)
                if size > foreign.JITCODE_MAX_OPS:
                    why = (f"skipped: the derivatives with the program substituted in would have at least "
                           f"{size:.2g} operations (JiTCODE takes one expression per derivative)")
            if why:
                runs.skip(label, variant, why)
                continue
            repeats = s.repeats if fast else s.slow_repeats

            def measure(build=build, grid=grid, repeats=repeats):  # in a child process: see in_child
                run, setup, info = build(target.equations, x0, p, grid, workdir)
                timing, (states, stats) = timed(run, repeats, s.budget)
                return setup, info, timing, states, stats

            status, value = in_child(measure, s.deadline)
            with_base(variant, target, grid, target_tight.states)
            if status == "ok":
                setup, info, timing, states, stats = value
                runs.record(label, variant, float(grid[-1]), timing, states, stats, target_tight.states[:len(grid)],
                            setup, {"info": info})
            else:
                runs.skip(label, variant, value, float(grid[-1]))
    runs.ratios()
    out["runs"] = runs.rows
    return out


def call_overhead() -> dict:
    """Cost of simulate() itself: a call that integrates nothing (the only output time is t0)."""
    path = ROOT / "models" / "examples" / "mass_spring_damper.bg"
    model = fb.compile(path)
    timing, _ = timed(lambda: model.simulate(t_eval=[0.0]), 2001, 5.0)
    return {"simulate_t0_only_us": timing["seconds"] * 1e6}


# ---------------------------------------------------------------------------------------------
# the targets (issue 14) on the 3-D finger


def targets(models: list[dict]) -> list[dict]:
    finger = next((m for m in models if m["model"] == "index_finger.bg"), None)
    out = []

    def row(name, target, measured, met, how, unit="x", on=BASE):
        """One target; `on`: the row (or rows) it is measured on."""
        out.append({"target": name, "target_value": target, "measured": measured, "met": met, "how": how,
                    "unit": unit, "row": on})

    if finger is not None:
        by = {(r["simulator"], r["variant"], r["t_end"]): r for r in finger["runs"] if r.get("seconds")}

        for label in (BASE, PLAIN):  # simulate() as a user calls it (refined), and without refinement
            base = by.get((label, "exact", finger["t_end"]))
            if not (base and base.get("steps")):
                continue
            per_step = base["seconds"] / base["steps"] * 1e6
            row("time per step, scenario 1", "<= 20 us (stretch 10)", per_step, per_step <= 20,
                f"wall time of {label} over t = 0..{finger['t_end']:g} s / its {base['steps']} steps "
                f"(CPU: {base['cpu_seconds'] / base['steps'] * 1e6:.3g} us)", unit=" us", on=label)
            per_second = base["seconds"] / finger["t_end"]
            row("time per simulated second, scenario 1", "<= 0.1 s", per_second, per_second <= 0.1,
                f"wall time of {label} / {finger['t_end']:g} s simulated", unit=" s", on=label)
        for label, name, target in (("Python ref (scikits.odes CVODE)", "faster than the Python reference", 150),
                                    ("Python ref (scipy BDF)", "faster than scipy BDF", 500)):
            r = next((r for (lab, v, _), r in by.items() if lab == label and v == "exact" and r.get("ratio")), None)
            value = r["ratio"] if r else None
            row(name, f">= {target}x", value, value is not None and value >= target,
                f"wall time of {label} / {r['base']} over t = 0..{r['t_end']:g} s (CPU time: "
                f"{_f(r['cpu_ratio'], '.3g')}x; like for like: the reference does not refine)" if r else "not measured",
                on=r["base"] if r else PLAIN)
        klu, fd = by.get(("C, KLU, analytic J", "exact", finger["t_end"])), by.get(
            ("C, dense, CVODE FD J", "exact", finger["t_end"]))
        value = fd["seconds"] / klu["seconds"] if klu and fd else None
        cpu = fd["cpu_seconds"] / klu["cpu_seconds"] if klu and fd and klu["cpu_seconds"] > 0 else None
        row("analytic sparse Jacobian vs CVODE's FD dense Jacobian", ">= 2x", value,
            value is not None and value >= 2, "wall time of C, dense, CVODE FD J / C, KLU, analytic J over "
            f"t = 0..{finger['t_end']:g} s (CPU time: {_f(cpu, '.3g')}x; both refined, as simulate() runs them)",
            on="C, KLU, analytic J; C, dense, CVODE FD J")
        c = finger["compile"]
        row("cold compile of the 3-D finger", "<= 15 s", c["wall"], c["wall"] <= 15,
            f"model file to loaded library, empty cache, wall time, gcc included (CPU time: {c['cpu']:.1f} s)",
            unit=" s", on="compile")
    slower = []
    compared = 0
    for m in models:
        for r in m["runs"]:
            if r["simulator"].startswith("CasADi") and r.get("ratio") is not None:
                compared += 1
                if r["ratio"] <= 1:
                    slower.append(f"{m['model']} ({r['simulator']} / {r['base']}: {r['ratio']:.2f}x)")
    if compared:
        row("faster than CasADi's cvodes on every model", "every CasADi row > 1x",
            f"{compared - len(slower)} of {compared} rows", not slower,
            "CasADi wall time / C, auto on the same (smoothed) model (C, auto, refine=False where the model "
            "refines: CasADi does not); C not faster on: " + (", ".join(slower) or "none"), on=f"{BASE} or {PLAIN}")
    return out


# ---------------------------------------------------------------------------------------------
# the report


def _f(value, fmt: str, missing: str = "-") -> str:
    return missing if value is None else format(value, fmt)


def _ms(seconds) -> str:
    if seconds is None:
        return "-"
    return f"{seconds * 1e3:,.0f}" if seconds >= 1 else f"{seconds * 1e3:.4g}"


def markdown(meta: dict, models: list[dict], goals: list[dict], overhead: dict, notes: list[str]) -> str:
    tools = ", ".join(f"{k} {v}" if v else f"{k} not installed" for k, v in meta["foreign"].items())
    lines = [f"# fingerbg benchmark ({meta['date']})", "",
             f"`{meta['command']}` on {meta['machine']} ({meta['cpus']} CPUs, shared: timings are indicative). "
             f"Every simulator: rtol = {RTOL}, atol = {ATOL}, the same output grid (examples t = 0..10 s every "
             "10 ms; finger t = 0..1 s every 1 ms, scenario 1: F_EDC = 4 N, F_EIP = 3 N ramped over 0.2 s; "
             "chain t = 0..0.1 s every 1 ms), the same parameters and initial state.", "",
             "* **time**: wall time (CPU time beside it), median of repeats (up to 21 for C and CasADi, 3 for Python and JiTCODE, "
             f"as many as fit {meta['budget_s']:g} s per row; the count is in the table). **× C**: against `C, auto` "
             "(simulate() as a user calls it; its linear solver in brackets) on the same model variant over the same "
             "span; where that call refines on the model's invariants (the fingers, docs/language.md \"Refinement\"), "
             f"the tools that do not refine (Python ref, CasADi, JiTCODE) against `{PLAIN}`, like for like. The slow simulators run a shorter span on the large models (column span); their ratio is "
             "against `C, auto` re-run on that span.",
             "* **error**: max over states and output times of |x - x_tight| / (rtol max|x_tight| + atol), in "
             f"units of the requested tolerance, against the C path at rtol {TIGHT['rtol']}, atol {TIGHT['atol']} "
             "on the same model variant (the finger's many switches make its trajectories sensitive: errors of "
             "10-1000 tolerances there are its conditioning, not a solver's fault).",
             "* **compile [s]**: ours is the cold compile, model file to loaded library with an empty cache (parse, "
             "equations and analytic Jacobian, C generation, gcc); the other C rows use the same library. Python "
             "ref: building the lambdified functions. CasADi: translating our program to SX and constructing the "
             "integrator (with jit on, gcc on its functions too). JiTCODE: translating with the program "
             "substituted into each derivative, its symbolic Jacobian (JiTCODE's defaults: simplified through "
             "sympy) and gcc; skipped where that substituted form would be too large (at least "
             f"{foreign.JITCODE_MAX_OPS:,} operations, a lower bound computed without building it). A foreign tool's build and timed runs run in a child "
             f"process with a deadline of {meta['deadline_s']:g} s.",
             f"* **foreign tools**: {tools} (bench/foreign.py; `pip install casadi jitcode`). They have no exact "
             "switching: on a model with switching surfaces they run the model smoothed (`option switching = "
             "smooth(w)`: every switch a smooth blend of width w, no surfaces left), and so does the `C, auto` row "
             "labelled *smoothed w=...* they are compared with; the exact-switching C rows stay. w per model, and "
             "how far the smoothed solution is from the exact one, under Smoothing below.", ""]
    lines += notes
    lines += ["| model | states | variant | simulator | span [s] | compile [s] | time [ms] | × C | CPU [ms] | runs | "
              "steps | RHS evals | Jac evals | error [tol] |",
              "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        for r in m["runs"]:
            head = f"| {m['model']} | {m['states']} | {r['variant']} | {r['simulator']}"
            if r.get("seconds") is None:
                lines.append(f"{head} | {_f(r['t_end'], 'g')} | - | {r.get('note', '-')} | - | - | - | - | - | - | - |")
                continue
            solver = f" ({r['solver']})" if r["simulator"] == BASE and r.get("solver") else ""
            lines.append(f"{head}{solver} | {r['t_end']:g} | {_f(r['compile_seconds'], '.3g')} | {_ms(r['seconds'])} | "
                         f"{_f(r['ratio'], '.3g')} | {_ms(r['cpu_seconds'])} | {r['repeats']} | {_f(r['steps'], 'd')} | {_f(r['rhs_evals'], 'd')} | "
                         f"{_f(r['jac_evals'], 'd')} | {r['error']:.2g} |")
    if goals:
        lines += ["", "## Targets (issue 14, on the 3-D finger models/finger/index_finger.bg; MuJoCo's in "
                  "mujoco.md, the 642-state chain's in compile_scaling.md)", "",
                  "| target | wanted | measured | met | measured on | how |", "|---|---|---|---|---|---|"]
        for g in goals:
            value = g["measured"]
            shown = f"{value:.3g}{g.get('unit', 'x')}" if isinstance(value, float) else str(value)
            met = "yes" if g["met"] else "**no**"
            lines.append(f"| {g['target']} | {g['target_value']} | {shown} | {met} | {g.get('row', BASE)} | {g['how']} |")
    lines += ["", "## Compile", "",
              "| model | states | Jacobian nnz | surfaces | cold wall [s] | cold CPU [s] | of which gcc [s] | "
              "warm [s] | smoothed model: cold wall [s] |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        c, sm = m["compile"], m["smoothing"]
        lines.append(f"| {m['model']} | {m['states']} | {m['jacobian_nnz']} | {m['surfaces']} | {c['wall']:.2f} | "
                     f"{c['cpu']:.2f} | {_f(c['c_compiler'], '.2f')} | {c['warm']:.3f} | "
                     f"{_f(sm['compile']['wall'] if sm else None, '.2f')} |")
    smoothed = [m for m in models if m["smoothing"]]
    if smoothed:
        lines += ["", "## Smoothing (the models the foreign tools run smoothed)", "",
                  "| model | w | why this w | surfaces left | smoothed vs exact (tight solutions) [tol] | "
                  "largest change of an output |", "|---|---:|---|---:|---:|---|"]
        for m in smoothed:
            sm = m["smoothing"]
            change = ", ".join(f"{k} {v:.2g}" for k, v in sm["outputs_max_abs_change"].items()) or "-"
            lines.append(f"| {m['model']} | {sm['width']:g} | {sm['why']} | {sm['surfaces_left']} | "
                         f"{sm['error_vs_exact']:.2g} | {change} |")
    lines += ["", "## Profile (C, auto, Model.profile)", "",
              "| model | linear solver | steps | RHS evals | Jac evals | lin. setups | RHS [ns] | Jacobian [ns] | "
              "setup [ns] | solve [ns] | RHS share | Jacobian share | linear solver share | CVODE rest |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for m in models:
        p = m["profile"]
        if "note" in p:
            lines.append(f"| {m['model']} | {p['note']} |" + " |" * 12)
            continue
        lines.append(f"| {m['model']} | {p['linear_solver']} | {p['steps']} | {p['rhs_evals']} | {p['jac_evals']} | "
                     f"{p['lin_setups']} | {p['rhs_ns']:.0f} | {p['jacobian_ns']:.0f} | {p['lin_setup_ns']:.0f} | "
                     f"{p['lin_solve_ns']:.0f} | {p['share_rhs']:.0%} | {p['share_jacobian']:.0%} | "
                     f"{p['share_linear_solver']:.0%} | {p['share_cvode_rest']:.0%} |")
    swell = [f"{m['model']} {r['info']['program_ops']} → {r['info']['substituted_ops']}"
             for m in models for r in m["runs"] if r["simulator"].startswith("JiTCODE") and r.get("info")]
    lines += ["", "Foreign rows: CasADi's cvodes is SUNDIALS CVODES (BDF, Newton) with CasADi's own linear solver "
              "(its default, \"qr\", sparse) on the AD Jacobian, called once for the whole grid; jit on compiles its "
              "DAE and Jacobian functions with gcc -O2. JiTCODE LSODA is scipy's LSODA stepped from Python with "
              "JiTCODE's compiled f and Jacobian, one integrate() call per output time (no step count)."]
    if swell:
        lines += ["", "Expression swell of the JiTCODE input (operations in our straight-line program → in the "
                  "derivatives with the program substituted, as trees): " + ", ".join(swell)]
    lines += ["", f"Python overhead of one simulate() call (one output time, t_eval=[0]): "
              f"{overhead['simulate_t0_only_us']:.1f} µs median.",
              "", f"Run time of this benchmark: {meta['run_seconds'] / 60:.1f} min."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="development: few repeats, spans cut to a fifth")
    ap.add_argument("--only", default="", help="comma-separated words: keep models whose family or name has one")
    ap.add_argument("--chain", default="1,4,16", help="chain sizes N (default 1,4,16; empty: none)")
    ap.add_argument("--no-foreign", action="store_true", help="skip CasADi and JiTCODE")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for bench.md and bench.json")
    ap.add_argument("--deadline", type=float, help="seconds for each foreign tool's build and runs (default 150, "
                    "quick 60): JiTCODE's symbolic work on the larger models runs into it")
    ap.add_argument("--render", type=Path, help="only write bench.md again from this bench.json")
    args = ap.parse_args(argv)
    if args.render:
        data = json.loads(args.render.read_text())
        notes = data.get("notes", [])
        text = markdown(data["meta"], data["models"], targets(data["models"]), data["call_overhead"], notes)
        (args.out / "bench.md").write_text(text)
        print(text)
        return
    asked = [w.strip() for w in args.only.split(",") if w.strip()]
    extras = [w for w in asked if w in EXTRAS] if asked else list(EXTRAS)
    if asked and len(extras) == len(asked):
        run_extras(extras, args)
        return
    settings = Settings(foreign=not args.no_foreign)
    if args.quick:
        settings = Settings(repeats=3, slow_repeats=1, budget=1.0, span_scale=0.2, foreign=not args.no_foreign,
                            deadline=60.0)
    if args.deadline:
        settings.deadline = args.deadline
    started = time.perf_counter()
    sizes = [int(n) for n in args.chain.split(",") if n.strip()]
    chains, chain_note = chain_cases(sizes) if sizes else ([], None)
    cases = example_cases() + finger_cases() + chains
    words = [w.strip() for w in args.only.split(",") if w.strip()]
    if words:
        cases = [c for c in cases if any(w in c.family or w in c.name for w in words)]
    cases = [c for c in cases if not isinstance(c.source, Path) or c.source.exists()]
    versions = foreign.versions()
    cache = tempfile.mkdtemp(prefix="fingerbg-bench-cache-")  # empty: every first compile below is cold
    workdir = tempfile.mkdtemp(prefix="fingerbg-bench-foreign-")  # the foreign tools' compiler scratch
    previous = os.environ.get("FINGERBG_CACHE")
    os.environ["FINGERBG_CACHE"] = cache
    try:
        models = [bench_case(c, settings, versions, workdir) for c in cases]
        overhead = call_overhead()
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(workdir, ignore_errors=True)
        if previous is None:
            os.environ.pop("FINGERBG_CACHE", None)
        else:
            os.environ["FINGERBG_CACHE"] = previous
    goals = targets(models)
    meta = {"command": "python bench/run_bench.py" + (" " + " ".join(argv if argv is not None else sys.argv[1:])
                                                      if (argv if argv is not None else sys.argv[1:]) else ""),
            "python": sys.version.split()[0], "machine": platform.machine(), "cpus": os.cpu_count(),
            "rtol": RTOL, "atol": ATOL, "tight": TIGHT, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "foreign": versions, "quick": args.quick, "budget_s": settings.budget, "deadline_s": settings.deadline, "span_scale": settings.span_scale,
            "run_seconds": time.perf_counter() - started}
    notes = []
    if args.quick:
        notes += ["**Quick run (`--quick`)**: spans cut to a fifth, at most 3 repeats: for development only.", ""]
    if chain_note:
        notes += [f"Chain family not run: {chain_note}.", ""]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps({"meta": meta, "models": models, "targets": goals,
                                                     "call_overhead": overhead, "notes": notes}, indent=1, default=str))
    text = markdown(meta, models, goals, overhead, notes)
    (args.out / "bench.md").write_text(text)
    print(text)
    run_extras(extras, args)


def run_extras(names: list[str], args) -> None:
    """The benches of EXTRAS (bench/mujoco_finger.py: MuJoCo on the FDP task; bench/bgt_chain.py:
    BondGraphTools on the mass-spring-damper chain), with --quick and --out passed on."""
    import importlib

    for name in names:
        importlib.import_module(EXTRAS[name]).main((["--quick"] if args.quick else []) + ["--out", str(args.out)])


if __name__ == "__main__":
    main()
