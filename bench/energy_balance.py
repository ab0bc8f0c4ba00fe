"""The finger's energy balance in every scenario and in issue 13's four runs (item 3), both variants.

Issue 13's criterion: ptp(E_balance) <= 1e-6 * W_in(end) in each run, at the run's own tolerances.
E_balance = E_total + W_diss - W_in is constant along the exact flow (models/finger/finger.bg), so its
spread over a run is the integration error of the energy, summed over the steps.

* the scenarios (models/finger/scenarios/scenarioN_*.py) run with their default arguments (rtol 1e-6,
  atol 1e-9) through their own main(); every `Model.simulate` call they make (also those inside
  `simulate_many`, scenario 3) is recorded, and each run is one row;
* issue 13's four runs: planar or 3-D finger, `simulate(t_end=1, dt=1e-3, rtol=1e-6, atol=1e-9)` with
  F_FDS 14.4; F_FDP 14.4 and mu_hook 0; F_EDC 12; and F_tone 0, F_EDC = F_EIP = 4 N for 0.6 s
  (dt 2e-3, as tests/test_finger_energy.py runs it).

    PYTHONPATH=. .venv/bin/python bench/energy_balance.py [--variant planar|3d|both] [--skip-scenarios]
                                  [--rtol 1e-6] [--mechanism] [--refine compare|on|off]
                                  [--out bench/results/energy_balance]

Every run is made as simulate() makes it by default, with invariant-driven refinement on the finger's
declared `energy_balance` invariant (docs/language.md, "Invariants"), and (--refine compare, the default)
also with refine=False just before it: the table shows both, and the CPU time of the refined call over
the plain one's.  --refine on|off makes only one of them.

writes OUT.md (a table per variant) and OUT.json, with the machine's load.  --rtol runs everything
at that rtol (atol = 1e-3 rtol, the issue's ratio), --max-order with that highest BDF order.
--mechanism adds the analysis of the runs above the bound (FAILING) against runs at rtol 1e-11: where
the balance drifts and how much one step may change it under the error test; the local error of each
output interval there, split into the stored energy E_total(x) and the two accumulators; the change
of the drift if W_in and W_diss were quadratures of their power on CVODE's dense output instead of
BDF-integrated states; CVODE's order across the window; the drift by highest order and by rtol; and
the same questions on two small models with a known energy (the undamped LC tank, bench/soft_stop.bg).
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "models" / "finger" / "scenarios"))

import fingerbg_compiler as fb  # noqa: E402
from fingerbg_compiler.model import Model  # noqa: E402

MODELS = {"planar": ROOT / "models" / "finger" / "index_finger_planar.bg",
          "3d": ROOT / "models" / "finger" / "index_finger.bg"}
ISSUE_RUNS = {  # name: (params, t_end, dt)
    "FDS 14.4": (dict(F_FDS=14.4), 1.0, 1e-3),
    "FDP 14.4, mu_hook 0": (dict(F_FDP=14.4, mu_hook=0.0), 1.0, 1e-3),
    "EDC 12": (dict(F_EDC=12.0), 1.0, 1e-3),
    "F_tone 0, EDC + EIP 4": (dict(F_tone=0.0, F_EDC=4.0, F_EIP=4.0), 0.6, 2e-3),
}
SCENARIOS = ("scenario1_extensors", "scenario2_flexion_order", "scenario3_ratio_sweep",
             "scenario4_hook_friction", "scenario5_band_shift")
BOUND = 1e-6


TIGHT = dict(rtol=1e-11, atol=1e-14)


def timed(simulate, *args, **kwargs):
    """simulate(*args, **kwargs), its result with the CPU seconds of the call (result.cpu_s)."""
    start = time.process_time()
    result = simulate(*args, **kwargs)
    result.cpu_s = time.process_time() - start
    return result


def row(label: str, result, kwargs: dict, plain=None) -> dict:
    """One run's row; `plain`: the same call with refine=False (or None)."""
    w_in = float(result["W_in"][-1])
    spread = float(np.ptp(result["E_balance"]))
    return {"run": label, "rtol": kwargs.get("rtol", 1e-6), "atol": kwargs.get("atol", 1e-8),
            "max_order": int(kwargs.get("max_order", 0)) or 5,
            "dt": float(result.t[1] - result.t[0]) if len(result.t) > 1 else float("nan"),
            "t_end": float(result.t[-1]), "W_in_end": w_in, "ptp_E_balance": spread,
            "tol_end": float(result["energy_balance.tol"][-1]),  # the declared tolerance at the last row
            "ratio": spread / w_in if w_in else float("inf"), "steps": int(result.stats.get("steps", 0)),
            "events": int(result.stats.get("n_events", 0)), "cpu_s": result.cpu_s,
            "refinements": int(result.stats.get("refinements", 0)),
            "refined_intervals": int(result.stats.get("refined_intervals", 0)),
            "refine_unresolved": int(result.stats.get("refine_unresolved", 0)),
            "refine": kwargs.get("refine", "default"),
            "plain": None if plain is None else {
                "ptp_E_balance": float(np.ptp(plain["E_balance"])),
                "ratio": float(np.ptp(plain["E_balance"]) / plain["W_in"][-1]) if plain["W_in"][-1] else float("inf"),
                "steps": int(plain.stats.get("steps", 0)), "cpu_s": plain.cpu_s}}


@contextlib.contextmanager
def recording(rows: list, prefix: str, solver: dict, compare: bool = True):
    """Every Model.simulate call made inside, as a row of `rows` (labelled by its forces), with the
    solver options `solver` (e.g. max_order, refine) added to those the caller gives; `compare`: each
    call also made with refine=False just before (the row's plain columns)."""
    original = Model.simulate

    @functools.wraps(original)  # (simulate_many binds its arguments to simulate's signature)
    def simulate(self, *args, **kwargs):
        kwargs = solver | kwargs
        plain = timed(original, self, *args, **(kwargs | {"refine": False})) if compare else None
        result = timed(original, self, *args, **kwargs)
        forces = {k: v for k, v in (kwargs.get("params") or {}).items() if v and k.startswith(("F_", "mu_", "LB"))}
        shown = ", ".join(f"{k} {v:.4g}" for k, v in forces.items()) or "passive"
        if kwargs.get("t0"):
            shown += f", from t0 {kwargs['t0']:.3g}"
        rows.append(row(f"{prefix}: {shown}", result, kwargs, plain))
        return result

    Model.simulate = simulate
    try:
        yield
    finally:
        Model.simulate = original


def scenario_rows(variant: str, rtol: float, solver: dict, compare: bool) -> list[dict]:
    import importlib
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as out:
        for i, name in enumerate(SCENARIOS, 1):
            main = importlib.import_module(name).main
            with recording(rows, f"scenario {i}", solver, compare), contextlib.redirect_stdout(io.StringIO()):
                main(["--variant", variant, "--out", out, "--rtol", repr(rtol), "--atol", repr(rtol * 1e-3)])
            print(f"  scenario {i} done ({sum(r['run'].startswith(f'scenario {i}') for r in rows)} runs)", flush=True)
    return rows


def issue_rows(model, rtol: float, solver: dict, compare: bool) -> list[dict]:
    rows = []
    for name, (params, t_end, dt) in ISSUE_RUNS.items():
        kwargs = dict(t_end=t_end, dt=dt, params=params, rtol=rtol, atol=rtol * 1e-3, max_steps=10**6, progress=False,
                      **solver)
        plain = timed(model.simulate, **(kwargs | {"refine": False})) if compare else None
        result = timed(model.simulate, **kwargs)
        rows.append(row(f"issue 13: {name}", result, kwargs, plain))
        print(f"  {rows[-1]['run']}: {rows[-1]['ratio']:.2e}", flush=True)
    return rows


def summary(rows: list[dict]) -> str:
    """How many runs are above the bound and above the declared tolerance, and, with the plain runs,
    the steps and CPU time of all the refined runs over the plain ones'."""
    text = (f"{len(rows)} runs, {sum(r['ratio'] > BOUND for r in rows)} above the bound, "
            f"{sum(r['ptp_E_balance'] > r['tol_end'] for r in rows)} above the declared tolerance at the end")
    if all(r.get("plain") for r in rows):
        plain = [r["plain"] for r in rows]
        text += (f"; plain: {sum(p['ratio'] > BOUND for p in plain)} above the bound, "
                 f"{sum(p['ptp_E_balance'] > r['tol_end'] for p, r in zip(plain, rows))} above the tolerance; "
                 f"refined / plain, summed over the runs: steps {sum(r['steps'] for r in rows) / sum(p['steps'] for p in plain):.2f}, "
                 f"CPU {sum(r['cpu_s'] for r in rows) / sum(p['cpu_s'] for p in plain):.2f}")
    return text


def table(rows: list[dict]) -> list[str]:
    """The runs' rows; with the plain runs (refine=False) beside, their ptp / W_in, steps and the CPU time
    of the refined run over the plain one's."""
    compare = all(r.get("plain") for r in rows)
    head = ("| run | rtol | atol | dt | t_end | W_in(end) [J] | ptp(E_balance) [J] | ptp / W_in | "
            f"<= {BOUND:g} | <= tol(end) | steps | events | refined intervals (attempts, unresolved) |")
    lines = [head + (" plain: ptp / W_in | plain: <= tol(end) | plain steps | CPU refined / plain |" if compare else ""),
             "|---|---:|---:|---:|---:|---:|---:|---:|---|---|---:|---:|---:|" + ("---:|---|---:|---:|" if compare else "")]
    for r in rows:
        line = (f"| {r['run']} | {r['rtol']:g} | {r['atol']:g} | {r['dt']:g} | {r['t_end']:g} | "
                f"{r['W_in_end']:.4g} | {r['ptp_E_balance']:.3g} | {r['ratio']:.2e} | "
                f"{'yes' if r['ratio'] <= BOUND else '**no**'} | {'yes' if r['ptp_E_balance'] <= r['tol_end'] else '**no**'} | "
                f"{r['steps']} | {r['events']} | "
                f"{r['refined_intervals']} ({r['refinements']}, {r['refine_unresolved']}) |")
        if compare:
            p = r["plain"]
            line += (f" {p['ratio']:.2e}{'' if p['ratio'] <= BOUND else ' (over)'} | "
                     f"{'yes' if p['ptp_E_balance'] <= r['tol_end'] else 'no'} | {p['steps']} | "
                     f"{r['cpu_s'] / p['cpu_s']:.2f} |" if p["cpu_s"] > 0 else " |")
        lines.append(line)
    return lines

# ---------------------------------------------------------------------------------------------
# --mechanism: the runs above the bound at rtol 1e-6, against runs at rtol 1e-11

_SCENARIO5 = dict(F_EDC=4.0, F_EIP=3.0, F_LUM=1.0, F_DI=1.0, F_PI=1.0, t_ramp=0.2)  # scenario5_band_shift.py's load
FAILING = {  # name: (variant, params, t_end, dt), as the table above runs them
    "3d, issue 13: FDP 14.4, mu_hook 0": ("3d", dict(F_FDP=14.4, mu_hook=0.0), 1.0, 1e-3),
    "planar, scenario 2: passive": ("planar", dict(t_ramp=0.3), 0.6, 1e-3),
    "planar, scenario 5: LB_r_y 0, LB_u_y -0.0005": ("planar", _SCENARIO5 | dict(LB_r_y=0.0, LB_u_y=-0.0005), 0.5, 2e-3),
    "planar, scenario 5: LB_r_y -0.001, LB_u_y -0.0015": ("planar", _SCENARIO5 | dict(LB_r_y=-0.001, LB_u_y=-0.0015), 0.5,
                                                           2e-3),
}
QUADRATURE_PANELS = 2000  # Simpson panels over the window (halving them moves W_in by ~1e-15 W_in)


def run(model, name: str, **options):
    _, params, t_end, dt = FAILING[name]
    kwargs = dict(t_end=t_end, dt=dt, params=params, rtol=1e-6, atol=1e-9, max_steps=10**6, progress=False,
                  refine=False)  # (the mechanism is the plain integrator's)
    if "t_eval" in options:
        kwargs.update(t_end=None, dt=None)
    return model.simulate(**(kwargs | options))


def loss_window(error: np.ndarray) -> tuple[int, int]:
    """The output rows (a, b) around the largest change of `error` between two rows, as far as it
    keeps that sign: error[b] - error[a] is the drift of that stretch."""
    change = np.diff(error)
    first = last = int(np.argmax(np.abs(change)))
    sign = np.sign(change[first])
    while first > 0 and np.sign(change[first - 1]) == sign:
        first -= 1
    while last + 1 < len(change) and np.sign(change[last + 1]) == sign:
        last += 1
    return first, last + 1


def drift_anatomy(model, name: str, r, tight) -> dict:
    """The run at rtol 1e-6 against one at rtol 1e-11 at the same output times (units: W_in(end))."""
    from fingerbg_compiler.analysis import output_jacobian
    w = float(tight["W_in"][-1])
    error = {n: (r[n] - tight[n]) / w for n in ("E_balance", "E_total", "W_in", "W_diss")}
    a, b = loss_window(error["E_balance"])
    x, t = tight.states[a], float(tight.t[a])
    p = model.parameter_vector(FAILING[name][1])
    g = output_jacobian(model, ("E_balance",), t, x, np.concatenate([p, model.mode_vector(t, x, p)]))[0]
    tol = 1e-6 * np.abs(x) + 1e-9
    steps = [run(model, name, t_end=float(r.t[k])).stats["steps"] if k else 0 for k in (a, b)]
    scale = 1e-6 * np.max(np.abs(tight.states), axis=0) + 1e-9
    state_error = np.max(np.abs(r.states - tight.states), axis=0) / scale
    return {"run": name, "ratio": float(np.ptp(r["E_balance"]) / w), "tight_ratio": float(np.ptp(tight["E_balance"]) / w),
            "final": {n: float(e[-1]) for n, e in error.items()}, "rows": [a, b],
            "window": [float(r.t[a]), float(r.t[b])], "window_change": float(error["E_balance"][b] - error["E_balance"][a]),
            "window_events": int(sum(r.t[a] < e.t <= r.t[b] for e in r.events)), "window_steps": int(steps[1] - steps[0]),
            "step_allowance_l1": float(np.sum(np.abs(g) * tol) / w), "step_allowance_l2": float(np.linalg.norm(g * tol) / w),
            "state_error_median": float(np.median(state_error)), "state_error_max": float(state_error.max())}


def anatomy_lines(rows: list[dict]) -> list[str]:
    lines = ["## Where the plain runs (refine=False) of FAILING drift, the runs above the bound in session 8 (rtol 1e-6 against rtol 1e-11, units W_in(end))", "",
             "| run | ptp/W_in | tight | final error: E_balance = E_total + W_diss - W_in | one-sign window [s] | "
             "its change | events / steps in it | one step may change E_balance by (sum, rms) | "
             "state errors / tol (median, max) |", "|---|---:|---:|---|---|---:|---|---|---|"]
    for d in rows:
        f = d["final"]
        lines.append(f"| {d['run']} | {d['ratio']:.2e} | {d['tight_ratio']:.1e} | {f['E_balance']:+.2e} = "
                     f"{f['E_total']:+.2e} {f['W_diss']:+.2e} {-f['W_in']:+.2e} | {d['window'][0]:.3f}-{d['window'][1]:.3f} | "
                     f"{d['window_change']:+.2e} | {d['window_events']} / {d['window_steps']} | "
                     f"{d['step_allowance_l1']:.1e}, {d['step_allowance_l2']:.1e} | "
                     f"{d['state_error_median']:.0f}, {d['state_error_max']:.0f} |")
    return lines + [""]


def local_split(model, params: dict, r, rows, w: float) -> list[dict]:
    """Each output interval (t_k, t_k+1), k in `rows`: the run's change of E_balance there is its local
    error (a run at rtol 1e-11 from the run's own state at t_k keeps E_balance to ~1e-11 W_in), split
    into the errors at t_k+1 of E_total(x) and of the accumulators W_in, W_diss (units: w)."""
    out = []
    for k in rows:
        exact = model.simulate(t_eval=[r.t[k], r.t[k + 1]], t0=float(r.t[k]), params=params,
                               initial=dict(zip(model.state_names, r.states[k])), max_steps=10**6, progress=False,
                               refine=False, **TIGHT)
        part = {n: float(r[n][k + 1] - exact[n][-1]) / w for n in ("E_total", "W_in", "W_diss")}
        out.append({"t": [float(r.t[k]), float(r.t[k + 1])], "E_balance": float(r["E_balance"][k + 1] - r["E_balance"][k]) / w,
                    "exact_drift": float(np.ptp(exact["E_balance"])) / w, **part})
    return out


def local_lines(name: str, split: list[dict]) -> list[str]:
    lines = [f"### {name}: the local error of each output interval of the window, split (units W_in(end))", "",
             "Against a run at rtol 1e-11 restarted from the run's own state at the interval's start "
             "(its own drift: last column).", "",
             "| interval [s] | E_balance change | = E_total(x) | + W_diss | - W_in | restart's drift |",
             "|---|---:|---:|---:|---:|---:|"]
    for d in split:
        lines.append(f"| {d['t'][0]:.3f}-{d['t'][1]:.3f} | {d['E_balance']:+.3e} | {d['E_total']:+.3e} | "
                     f"{d['W_diss']:+.3e} | {-d['W_in']:+.3e} | {d['exact_drift']:.0e} |")
    return lines + [""]


def simpson(y: np.ndarray, h: float) -> np.ndarray:
    """The integral of the samples y (an odd count, spacing h) from the first to each even-numbered one."""
    return np.concatenate([[0.0], np.cumsum(h / 3 * (y[:-2:2] + 4 * y[1:-1:2] + y[2::2]))])


def quadrature_split(model, params: dict, t_a: float, t_b: float, before, panels: int, **options) -> dict:
    """The accumulators as quadratures: W_in and W_diss integrated by Simpson's rule from the power
    (their right-hand sides) on CVODE's dense output over [t_a, t_b] (output times there; `before`
    the output times before t_a) instead of as BDF states.  The change of E_balance over the window
    with either, on one trajectory [J]."""
    fine = np.linspace(t_a, t_b, 2 * panels + 1)
    r = model.simulate(t_eval=np.concatenate([before, fine]), params=params, progress=False, **({"refine": False} | options))
    x = r.states[len(before):]
    p = model.parameter_vector(params)
    modes = model.mode_vector(float(fine[panels]), x[panels], p)
    if any(not np.array_equal(model.mode_vector(float(t), y, p), modes) for t, y in zip(fine[::50], x[::50])):
        raise RuntimeError(f"a mode switches within {t_a:g}-{t_b:g} s: the window is not event-free")
    pm = np.concatenate([p, modes])
    power = np.array([model.rhs_with_modes(float(t), y, pm) for t, y in zip(fine, x)])
    h = float(fine[1] - fine[0])
    w_in, w_diss = (x[0, model.state_names.index(n)] + simpson(power[:, model.state_names.index(n)], h)
                    for n in ("W_in", "W_diss"))
    bdf = r["E_balance"][len(before)::2]
    quadrature = r["E_total"][len(before)::2] + w_diss - w_in
    return {"window": [t_a, t_b], "steps": int(r.stats["steps"]), "bdf": float(bdf[-1] - bdf[0]),
            "quadrature": float(quadrature[-1] - quadrature[0]), "ptp_bdf": float(np.ptp(bdf)), "ptp_quadrature": float(np.ptp(quadrature)),
            "W_in": float(x[-1, model.state_names.index("W_in")] - w_in[-1]),
            "W_diss": float(x[-1, model.state_names.index("W_diss")] - w_diss[-1])}


def orders_across(model, name: str, t_a: float, t_b: float, n: int = 20) -> list[tuple]:
    """CVODE's order and step size at n points of the window (runs stopped there, at the run's output
    times before: the last step's order and size), with the steps taken so far."""
    dt = FAILING[name][3]
    out = []
    for te in np.linspace(t_a, t_b, n + 1)[1:]:
        r = run(model, name, t_eval=np.append(np.arange(0.0, te - 1e-9, dt), te))
        out.append((float(te), int(r.stats["steps"]), int(r.stats["last_order"]), float(r.stats["last_step"])))
    return out


def option_sweep(model, name: str, variants: dict) -> dict:
    """ptp(E_balance)/W_in(end) and steps of the run with each set of options."""
    out = {}
    for label, options in variants.items():
        r = run(model, name, **options)
        out[label] = (float(np.ptp(r["E_balance"]) / r["W_in"][-1]), int(r.stats["steps"]))
    return out


def sweep_lines(title: str, sweep: dict) -> list[str]:
    lines = [title, "", "| run | ptp(E_balance) / W_in | steps |", "|---|---:|---:|"]
    for label, (ratio, steps) in sweep.items():
        lines.append(f"| {label} | {ratio:.2e}{'' if ratio <= BOUND else ' **'} | {steps} |")
    return lines + ["", "(** above the bound)", ""]


def analyse_run(model, name: str) -> tuple[dict, list[str]]:
    r, tight = run(model, name), run(model, name, **TIGHT)
    w = float(tight["W_in"][-1])
    anatomy = drift_anatomy(model, name, r, tight)
    a, b = anatomy["rows"]
    split = local_split(model, FAILING[name][1], r, range(a, b), w)
    before = r.t[r.t < r.t[a] - 1e-9]
    try:
        quadrature = quadrature_split(model, FAILING[name][1], float(r.t[a]), float(r.t[b]), before, QUADRATURE_PANELS,
                                      rtol=1e-6, atol=1e-9, max_steps=10**6)
    except RuntimeError as exc:  # modes switch in the window: the experiment needs one mode
        quadrature = {"skipped": str(exc)}
    orders = orders_across(model, name, float(r.t[a]), float(r.t[b]))
    by_order = option_sweep(model, name, {f"max_order {q}": dict(max_order=q) for q in (5, 4, 3, 2)})
    by_rtol = option_sweep(model, name, {f"rtol {q:g}": dict(rtol=q, atol=1e-3 * q) for q in (1e-6, 5e-7, 2e-7, 1e-7, 1e-8)})
    change = sum(d["E_balance"] for d in split)
    lines = local_lines(name, split) + [
        f"The window's local errors sum to {change:+.2e} W_in(end), {sum(d['E_total'] for d in split) / change:.0%} of it "
        "in E_total(x), the stored energy of states that err (no way of integrating the accumulators removes that "
        "part), the rest in the accumulators.", ""] + quadrature_lines(name, quadrature, w, r.stats["steps"]) + [
        f"### {name}: CVODE's order and step across the window (runs stopped there)", "",
        "| t [s] | steps so far | order | step [s] |", "|---:|---:|---:|---:|"]
    lines += [f"| {t:.4f} | {n} | {o} | {h:.2e} |" for t, n, o, h in orders] + [""]
    lines += sweep_lines(f"### {name}: by BDF's highest order (rtol 1e-6)", by_order)
    lines += sweep_lines(f"### {name}: by rtol (atol = 1e-3 rtol)", by_rtol)
    return {"anatomy": anatomy, "local_split": split, "quadrature": quadrature, "orders": orders, "by_order": by_order,
            "by_rtol": by_rtol}, lines


def quadrature_lines(name: str, q: dict, w: float, steps: int) -> list[str]:
    title = f"### {name}: W_in and W_diss as quadratures of their power on CVODE's dense output"
    if "skipped" in q:
        return [title, "", f"Not run: {q['skipped']}.", ""]
    return [
        title, "",
        f"Simpson's rule, {QUADRATURE_PANELS} panels over {q['window'][0]:.3f}-{q['window'][1]:.3f} s, on one run "
        f"(output times there: {q['steps']} steps in all, against {steps}).  Units W_in(end).", "",
        "| accumulator | E_balance change in the window | ptp in the window |", "|---|---:|---:|",
        f"| BDF states (as now) | {q['bdf'] / w:+.3e} | {q['ptp_bdf'] / w:.3e} |",
        f"| quadrature of the power on the dense output | {q['quadrature'] / w:+.3e} | {q['ptp_quadrature'] / w:.3e} |", "",
        f"(the BDF states less the quadratures at the window's end: W_in {q['W_in'] / w:+.1e}, W_diss {q['W_diss'] / w:+.1e})", ""]


# Smaller models with a known energy: (file, simulate arguments, the conserved output, its scale's name
# (None: its initial value))
SMALL_MODELS = {
    "undamped LC tank": (ROOT / "models" / "examples" / "lc_undamped.bg", dict(t_end=2.0, dt=1e-3), "E", None),
    "mass driven into a soft stop": (ROOT / "bench" / "soft_stop.bg", dict(t_end=0.5, dt=1e-3), "E_balance", "W_in"),
}


def small_model_lines() -> tuple[dict, list[str]]:
    out = {}
    lines = ["## Smaller models with a known energy, rtol 1e-6 (atol 1e-9)", "",
             "| model | max_order | steps | drift of the conserved output / scale (end, ptp) |", "|---|---:|---:|---|"]
    for label, (path, kwargs, name, scale_name) in SMALL_MODELS.items():
        model = fb.compile(path)
        for order in (5, 4, 3, 2, 1):
            r = model.simulate(**kwargs, rtol=1e-6, atol=1e-9, max_order=order, max_steps=10**7, progress=False,
                               refine=False)
            scale = float(r[scale_name][-1]) if scale_name else float(r[name][0])
            drift = (float(r[name][-1] - r[name][0]) / scale, float(np.ptp(r[name])) / scale)
            out[f"{label}, max_order {order}"] = (int(r.stats["steps"]),) + drift
            lines.append(f"| {label} | {order} | {r.stats['steps']} | {drift[0]:+.2e}, {drift[1]:.2e} |")
    path, kwargs, _, _ = SMALL_MODELS["mass driven into a soft stop"]
    n = int(round(kwargs["t_end"] / kwargs["dt"])) * 50
    q = quadrature_split(fb.compile(path), {}, 0.0, kwargs["t_end"], np.array([]), n, rtol=1e-6, atol=1e-9, max_steps=10**7)
    out["soft stop, quadrature"] = q
    lines += ["", f"The soft stop with W_in and W_diss as quadratures of their power on the dense output ({n} Simpson "
              f"panels): ptp(E_balance) {q['ptp_quadrature']:.3e} J, against {q['ptp_bdf']:.3e} J with the BDF states "
              f"({q['ptp_quadrature'] / q['ptp_bdf'] - 1:+.0%}).  A quadrature on the dense output is the exact work along "
              "the computed trajectory, so E_balance then shows all of that trajectory's energy error; the BDF "
              "accumulators err alike and cancel a part of it.  The LC tank's drift by order: at odd orders BDF's "
              "leading local error on an oscillation lies in its amplitude (the energy), at even orders in its "
              "phase.  Capping the order is no remedy for the finger: `--max-order 4` puts 6 of the 84 runs above "
              "the bound (bench/results/energy_balance_max_order4.md), against 4 at CVODE's 5 (the tables above).", ""]
    return out, lines


def analyse() -> dict:
    print("mechanism:", flush=True)
    results, lines = {}, []
    anatomies = []
    for name, (variant, *_) in FAILING.items():
        result, more = analyse_run(fb.compile(MODELS[variant]), name)
        results[name] = result
        anatomies.append(result["anatomy"])
        lines += more
    small, small_lines = small_model_lines()
    return {"runs": results, "small_models": small, "lines": anatomy_lines(anatomies) + lines + small_lines}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=("planar", "3d", "both"), default="both")
    p.add_argument("--skip-scenarios", action="store_true", help="only issue 13's four runs")
    p.add_argument("--rtol", type=float, default=1e-6, help="rtol of every run (atol = 1e-3 rtol)")
    p.add_argument("--max-order", type=int, default=0, help="BDF's highest order in every run (0: CVODE's, 5)")
    p.add_argument("--mechanism", action="store_true", help="the analysis of the planar runs above the bound")
    p.add_argument("--refine", choices=("compare", "on", "off"), default="compare",
                   help="invariant-driven refinement: the default (on) with each run also made without it "
                        "(compare), on only, or off only")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "energy_balance")
    args = p.parse_args(argv)
    load_start = os.getloadavg()[0]
    variants = ("planar", "3d") if args.variant == "both" else (args.variant,)
    results = {}
    for variant in variants:
        print(f"{variant}:", flush=True)
        model = fb.compile(MODELS[variant])
        solver = ({"max_order": args.max_order} if args.max_order else {}) | (
            {"refine": False} if args.refine == "off" else {})
        compare = args.refine == "compare"
        rows = issue_rows(model, args.rtol, solver, compare)
        if not args.skip_scenarios:
            rows += scenario_rows(variant, args.rtol, solver, compare)
        results[variant] = rows
    order = f", max_order {args.max_order}" if args.max_order else ""
    command = f"--rtol {args.rtol:g}" + (f" --max-order {args.max_order}" if args.max_order else "") + (
        " --mechanism" if args.mechanism else "") + (f" --refine {args.refine}" if args.refine != "compare" else "")
    lines = [f"# Energy balance of the finger (bench/energy_balance.py, rtol {args.rtol:g}{order}), load {load_start:.2f}", "",
             "Issue 13's criterion: ptp(E_balance) <= 1e-6 W_in(end) at each run's own tolerances.",
             "Each run with simulate's default, invariant-driven refinement on the finger's declared "
             "`energy_balance` invariant (docs/language.md, \"Invariants\"), and, unless --refine on|off, the "
             "same call with refine=False just before it (the plain columns; CPU time of the two calls by "
             "time.process_time, interleaved).",
             f"`bench/energy_balance.py {command}`", ""]
    for variant, rows in results.items():
        lines += [f"## {variant} ({summary(rows)})", ""] + table(rows) + [""]
    mechanism = {}
    if args.mechanism:
        mechanism = analyse()
        lines += mechanism.pop("lines")
    load_end = os.getloadavg()[0]
    lines[0] += f" -> {load_end:.2f}"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    args.out.with_suffix(".json").write_text(json.dumps({"load": [load_start, load_end], "runs": results, "mechanism": mechanism}, indent=1))
    print("\n".join(lines))
    return results


if __name__ == "__main__":
    main()
