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
                                  [--rtol 1e-6] [--mechanism] [--out bench/results/energy_balance]

writes OUT.md (a table per variant) and OUT.json, with the machine's load.  --rtol runs everything
at that rtol (atol = 1e-3 rtol, the issue's ratio).  --mechanism adds, on the planar finger, the
analysis of the runs above the bound (against a run at rtol 1e-11 at the same output times): where
the balance drifts, which part of it, how much one step may change it under the error test, how the
output spacing and the first step after each restart move it, and at which rtol the bound is met.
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


def row(label: str, result, wall: float, kwargs: dict) -> dict:
    w_in = float(result["W_in"][-1])
    spread = float(np.ptp(result["E_balance"]))
    return {"run": label, "rtol": kwargs.get("rtol", 1e-6), "atol": kwargs.get("atol", 1e-8),
            "dt": float(result.t[1] - result.t[0]) if len(result.t) > 1 else float("nan"),
            "t_end": float(result.t[-1]), "W_in_end": w_in, "ptp_E_balance": spread,
            "ratio": spread / w_in if w_in else float("inf"), "steps": int(result.stats.get("steps", 0)),
            "events": int(result.stats.get("n_events", 0)), "wall_s": wall}


@contextlib.contextmanager
def recording(rows: list, prefix: str):
    """Every Model.simulate call made inside, as a row of `rows` (labelled by its forces)."""
    original = Model.simulate

    @functools.wraps(original)  # (simulate_many binds its arguments to simulate's signature)
    def simulate(self, *args, **kwargs):
        start = time.perf_counter()
        result = original(self, *args, **kwargs)
        forces = {k: v for k, v in (kwargs.get("params") or {}).items() if v and k.startswith(("F_", "mu_", "LB"))}
        shown = ", ".join(f"{k} {v:.4g}" for k, v in forces.items()) or "passive"
        if kwargs.get("t0"):
            shown += f", from t0 {kwargs['t0']:.3g}"
        rows.append(row(f"{prefix}: {shown}", result, time.perf_counter() - start, kwargs))
        return result

    Model.simulate = simulate
    try:
        yield
    finally:
        Model.simulate = original


def scenario_rows(variant: str, rtol: float) -> list[dict]:
    import importlib
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as out:
        for i, name in enumerate(SCENARIOS, 1):
            main = importlib.import_module(name).main
            with recording(rows, f"scenario {i}"), contextlib.redirect_stdout(io.StringIO()):
                main(["--variant", variant, "--out", out, "--rtol", repr(rtol), "--atol", repr(rtol * 1e-3)])
            print(f"  scenario {i} done ({sum(r['run'].startswith(f'scenario {i}') for r in rows)} runs)", flush=True)
    return rows


def issue_rows(model, rtol: float) -> list[dict]:
    rows = []
    for name, (params, t_end, dt) in ISSUE_RUNS.items():
        kwargs = dict(t_end=t_end, dt=dt, params=params, rtol=rtol, atol=rtol * 1e-3, max_steps=10**6, progress=False)
        start = time.perf_counter()
        result = model.simulate(**kwargs)
        rows.append(row(f"issue 13: {name}", result, time.perf_counter() - start, kwargs))
        print(f"  {rows[-1]['run']}: {rows[-1]['ratio']:.2e}", flush=True)
    return rows


def table(rows: list[dict]) -> list[str]:
    lines = ["| run | rtol | atol | dt | t_end | W_in(end) [J] | ptp(E_balance) [J] | ptp / W_in | "
             f"<= {BOUND:g} | steps | events |", "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['rtol']:g} | {r['atol']:g} | {r['dt']:g} | {r['t_end']:g} | "
                     f"{r['W_in_end']:.4g} | {r['ptp_E_balance']:.3g} | {r['ratio']:.2e} | "
                     f"{'yes' if r['ratio'] <= BOUND else '**no**'} | {r['steps']} | {r['events']} |")
    return lines

# ---------------------------------------------------------------------------------------------
# --mechanism: the planar runs above the bound at rtol 1e-6

_SCENARIO3 = {f: 0.0 for f in ("F_EDC", "F_EIP", "F_LUM", "F_DI", "F_PI", "F_FDP", "F_FDS")} | {"drive_mtu": 0.0,
                                                                                            "t_ramp": 0.15}
FAILING = {  # name: (params, t_end, dt), as bench/energy_balance.py's table runs them
    "issue 13: EDC 12": (dict(F_EDC=12.0), 1.0, 1e-3),
    "scenario 3: F_EDC 6": (_SCENARIO3 | dict(F_EDC=6.0), 0.4, 2e-3),
    "scenario 3: F_EDC 2.25, F_DI 3.75": (_SCENARIO3 | dict(F_EDC=2.25, F_DI=3.75), 0.4, 2e-3),
}


def run(model, name: str, **options):
    params, t_end, dt = FAILING[name]
    kwargs = dict(t_end=t_end, dt=dt, params=params, rtol=1e-6, atol=1e-9, max_steps=10**6, progress=False)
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


def drift_anatomy(model, name: str) -> dict:
    """The run at rtol 1e-6 against one at rtol 1e-11 at the same output times (units: W_in(end))."""
    from fingerbg_compiler.analysis import output_jacobian
    r, tight = run(model, name), run(model, name, **TIGHT)
    w = float(tight["W_in"][-1])
    error = {n: (r[n] - tight[n]) / w for n in ("E_balance", "E_total", "W_in", "W_diss")}
    a, b = loss_window(error["E_balance"])
    x, t = tight.states[a], float(tight.t[a])
    p = model.parameter_vector(FAILING[name][0])
    g = output_jacobian(model, ("E_balance",), t, x, np.concatenate([p, model.mode_vector(t, x, p)]))[0]
    tol = 1e-6 * np.abs(x) + 1e-9
    steps = [run(model, name, t_end=float(r.t[k])).stats["steps"] if k else 0 for k in (a, b)]
    scale = 1e-6 * np.max(np.abs(tight.states), axis=0) + 1e-9
    state_error = np.max(np.abs(r.states - tight.states), axis=0) / scale
    return {"run": name, "ratio": float(np.ptp(r["E_balance"]) / w), "tight_ratio": float(np.ptp(tight["E_balance"]) / w),
            "final": {n: float(e[-1]) for n, e in error.items()},
            "window": [float(r.t[a]), float(r.t[b])], "window_change": float(error["E_balance"][b] - error["E_balance"][a]),
            "window_events": int(sum(r.t[a] < e.t <= r.t[b] for e in r.events)), "window_steps": int(steps[1] - steps[0]),
            "step_allowance_l1": float(np.sum(np.abs(g) * tol) / w), "step_allowance_l2": float(np.linalg.norm(g * tol) / w),
            "state_error_median": float(np.median(state_error)), "state_error_max": float(state_error.max())}


def anatomy_lines(rows: list[dict]) -> list[str]:
    lines = ["## Where the planar runs above the bound drift (rtol 1e-6 against rtol 1e-11, units W_in(end))", "",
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


def sweep(model, name: str, rtols, dts, **options) -> dict:
    """ptp(E_balance)/W_in(end) and steps for each rtol (atol = 1e-3 rtol) and output spacing."""
    out = {}
    for rtol in rtols:
        for dt in dts:
            r = run(model, name, rtol=rtol, atol=rtol * 1e-3, dt=dt, **options)
            out[f"{rtol:g} {dt:g}"] = (float(np.ptp(r["E_balance"]) / r["W_in"][-1]), int(r.stats["steps"]))
    return out


def sweep_lines(title: str, table: dict, rows, columns, row_label: str) -> list[str]:
    lines = [title, "", f"| {row_label} | " + " | ".join(f"dt {c:g}" for c in columns) + " |",
             "|---|" + "---:|" * len(columns)]
    for key, label in rows:
        cells = [table[f"{key} {c:g}"] for c in columns]
        lines.append(f"| {label} | " + " | ".join(f"{v:.2e}{'' if v <= BOUND else ' **'} ({n})" for v, n in cells) + " |")
    return lines + ["", "(** above the bound; steps in brackets)", ""]


# Parameters changed one at a time (diagnosis only, not proposals: the model's calibration stays):
# the resting tone, the friction at the hooks and over the bones, the smoothing and stiffness of the
# node contacts, the stiffening of the joint limits.
DIAGNOSTIC_CHANGES = {"as is": {}, "F_tone 0": dict(F_tone=0.0), "mu_hook 0": dict(mu_hook=0.0),
                      "mu_bone 0": dict(mu_bone=0.0), "w_node x10": dict(w_node=1e-2),
                      "k_node / 10": dict(k_node=1e4), "B_lim 40 (limits twice as sharp)": dict(B_lim=40.0),
                      "B_lim 10 (half as sharp)": dict(B_lim=10.0)}


def contribution_lines(model) -> list[str]:
    dts = (2e-3, 1e-3, 5e-4)
    lines = ["## EDC 12 at rtol 1e-6 with one parameter changed (diagnosis only)", "",
             "| change | " + " | ".join(f"dt {dt:g}" for dt in dts) + " |", "|---|" + "---:|" * len(dts)]
    params = FAILING["issue 13: EDC 12"][0]
    for label, change in DIAGNOSTIC_CHANGES.items():
        cells = []
        for dt in dts:
            try:
                r = model.simulate(t_end=1.0, dt=dt, params=params | change, rtol=1e-6, atol=1e-9, max_steps=10**6,
                                   progress=False)
                cells.append(f"{np.ptp(r['E_balance']) / r['W_in'][-1]:.2e}")
            except fb.SimulationError as exc:
                cells.append(f"fails at t = {exc.t_reached:.3g}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def analyse(model) -> dict:
    print("mechanism:", flush=True)
    anatomy = [drift_anatomy(model, name) for name in FAILING]
    dts = (1e-2, 2e-3, 1e-3, 5e-4)
    first_step = {"CVODE's": sweep(model, "issue 13: EDC 12", (1e-6,), dts)}
    for h in (1e-7, 1e-6):
        first_step[f"h_init {h:g}"] = sweep(model, "issue 13: EDC 12", (1e-6,), dts, h_init=h)
    merged = {f"{k} {key.split()[1]}": v for k, t in first_step.items() for key, v in t.items()}
    lines = anatomy_lines(anatomy) + sweep_lines(
        "## EDC 12 at rtol 1e-6: the output spacing moves the drift through the first step after each restart",
        merged, [(k, f"first step: {k}") for k in first_step], dts, "first step")
    rtols = (1e-6, 5e-7, 3e-7, 2e-7, 1e-7)
    by_rtol = {}
    for name in FAILING:
        spacing = dts if name.startswith("issue") else (2e-3, 1e-3)
        by_rtol[name] = sweep(model, name, rtols, spacing)
        lines += sweep_lines(f"## {name}: ptp(E_balance)/W_in(end) by rtol (atol = 1e-3 rtol)", by_rtol[name],
                             [(f"{r:g}", f"rtol {r:g}") for r in rtols], spacing, "rtol")
    lines += contribution_lines(model)
    return {"anatomy": anatomy, "first_step": first_step, "by_rtol": by_rtol, "lines": lines}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=("planar", "3d", "both"), default="both")
    p.add_argument("--skip-scenarios", action="store_true", help="only issue 13's four runs")
    p.add_argument("--rtol", type=float, default=1e-6, help="rtol of every run (atol = 1e-3 rtol)")
    p.add_argument("--mechanism", action="store_true", help="the analysis of the planar runs above the bound")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "energy_balance")
    args = p.parse_args(argv)
    load_start = os.getloadavg()[0]
    variants = ("planar", "3d") if args.variant == "both" else (args.variant,)
    results = {}
    for variant in variants:
        print(f"{variant}:", flush=True)
        model = fb.compile(MODELS[variant])
        rows = issue_rows(model, args.rtol)
        if not args.skip_scenarios:
            rows += scenario_rows(variant, args.rtol)
        results[variant] = rows
    lines = [f"# Energy balance of the finger (bench/energy_balance.py, rtol {args.rtol:g}), load {load_start:.2f}", "",
             "Issue 13's criterion: ptp(E_balance) <= 1e-6 W_in(end) at each run's own tolerances.",
             f"`bench/energy_balance.py --rtol {args.rtol:g}{' --mechanism' if args.mechanism else ''}`", ""]
    for variant, rows in results.items():
        failing = sum(r["ratio"] > BOUND for r in rows)
        lines += [f"## {variant} ({len(rows)} runs, {failing} above the bound)", ""] + table(rows) + [""]
    mechanism = {}
    if args.mechanism:
        mechanism = analyse(fb.compile(MODELS["planar"]))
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
