"""Calibration of the finger's extensor mechanism to Lee et al. 2008 (issue 16, item 6): reproduces the fit.

Lee, Chen, Towles and Kamper 2008 (J Biomech Eng 130:051014) loaded five cadaver index fingers with a
constant force on EDC and then on EIP, the finger held in a set of postures, and report (abstract):
  (L1) the terminal : central slip force ratio stays at about 1.7 : 1 across postures;
  (L2) the force reaching each slip falls as the IP joints flex;
  (L3) with the IP joints extended, flexing the MCP lowers the slip forces by more than 30 %;
and blame force dissipation into the surrounding structures for (L2) and (L3).  The physical
constraint beside them: with 15 N on any single tendon no joint passes its range of motion by more
than 3 degrees.  Nothing else is fitted to.

The planar finger is compiled with its retinacular tissue (DEFINES: finger.bg's structural `tissue`, off by
default because the tether has no gliding and is made for held postures); the 3-D one without it, until the
tissue is calibrated in 3-D.

The model's analogue of Lee's protocol (`held_split`):
  * the specimen set in the posture: th_<joint>0 = the posture, so that its network starts taut and
    unloaded there.  (The model has no lateral-band migration or hood gliding, which keep the real
    network taut across postures; a network of fixed band lengths moved from its rest posture goes
    slack on one side, and a frictionless node between slack bands is undetermined: the held steady
    state then has no isolated solution, measured in the report of this calibration.)
  * frictionless (mu_hook = mu_bone = 0): a steady state has no static friction anyway (the bristle
    states creep to zero at rest), and friction would make the equilibria non-isolated;
  * the joints held at the posture by Model.steady_state(fixed=...), like Lee's fixture (3-D: the MCP's
    ab/adduction held at 0 too);
  * loads: EDC alone 4 N, EIP alone 4 N, both 4 N each (about 10 % of their maximal forces).

The fits.  (1) `calibrate`: fingerbg_compiler.fit(kind="steady_state") of the band stiffnesses named in
FITTED, within the bounds in finger.bg, to the output TE_per_ES = 1.7 (weight 1/0.15: Lee's accepted
band 1.4-2.0 is +-2 sigma) under the three loads in the postures of FIT_POSTURES (made without the tissue).
(2) `calibrate_tissue`: the retinacular tissue's stiffnesses and recruitment exponent (finger.bg, columns
tk, tn of table joints: the parameters tis_<SB|CT|TR>.k, .n_rec) by least squares to (L1)-(L3) across postures (see TISSUE_FITTED).  The range-of-motion law
(A_lim, B_lim) is set by the 3-degree constraint, checked by `overshoot`.

    python models/finger/calibrate.py [--variant planar|3d|both] [--out results/] [--no-fit] [--neutral]
                                      [--tissue] [--max-nfev N]

writes results/calibration_<variant>.csv (the ratio table) and prints the fit, the table and the worst
overshoot (`--tissue`: fit (2) instead of (1)).

Measured at the file's values, with the tissue (2026-12-17, load ~15 on 2 cores), planar: T_TE/T_ES
1.66-1.79 in all 18 held cells (MCP 0/45, IP 0/30/60, EDC, EIP, both); T_TE under EDC 4 N 1.95, 1.85, 1.66
N at IP 0, 30, 60 (MCP 0), T_ES 1.17, 1.10, 0.97 N; MCP 45 with IP 0 lowers both by 40 % (both tendons:
36-38 %); worst overshoot under 15 N 0.58 deg (MCP under EDC).  The fit (2), planar, from tis_SB.k 3e3,
tis_CT.k 2e3, tis_TR.k 5e3, n_rec 4: 15 evaluations of 3 held postures, residuals (-0.19, 0.04, 0.005, 0.004).  Without the
tissue (define tissue = false) the slip forces rose with IP flexion (T_TE 2.69 -> 3.84 N) and with MCP
flexion (4.20 N at MCP 45).
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
if str(REPO) not in sys.path:  # this checkout's compiler
    sys.path.insert(0, str(REPO))

import fingerbg_compiler as fb  # noqa: E402

MODEL_FILES = {"3d": HERE / "index_finger.bg", "planar": HERE / "index_finger_planar.bg"}
JOINTS = ("MCP", "PIP", "DIP")
TENDONS = ("EDC", "EIP", "LUM", "DI", "PI", "FDP", "FDS")
LOADS = {"EDC": {"F_EDC": 4.0}, "EIP": {"F_EIP": 4.0}, "both": {"F_EDC": 4.0, "F_EIP": 4.0}}
FRICTIONLESS = {"mu_hook": 0.0, "mu_bone": 0.0}
RATIO = 1.7  # Lee et al. 2008: terminal : central slip
RATIO_BAND = (1.4, 2.0)  # issue 16's acceptance band
RATIO_SIGMA = 0.15  # the band as +-2 sigma
# Postures (MCP, PIP, DIP flexion in degrees; the IP joints together, as Lee's IP angle)
POSTURES = ((0, 0, 0), (0, 30, 30), (0, 60, 60), (45, 0, 0), (45, 30, 30), (45, 60, 60))
FIT_POSTURES = ((0, 0, 0), (0, 30, 30), (0, 60, 60))
FITTED = ("EA_CS", "EA_RM", "EA_ES", "EA_LB_r")  # the band stiffnesses fitted (bounds: finger.bg, 0.1 EA .. 10 EA)
OVERSHOOT_LIMIT_DEG = 3.0
OVERSHOOT_LOAD = 15.0  # N on a single tendon


# The finger as calibrated, per variant: planar with its retinacular tissue (finger.bg: made for Lee's held
# postures; fitted there); 3-D without it until the tissue is calibrated in 3-D (with the planar values its
# single-tendon held states leave the loading branch, and the held state at (0, 30, 30) under both tendons
# lies 1 % from the rest of a stiffly held run: the equilibria there are not isolated enough to test).
DEFINES = {"planar": {"tissue": True}, "3d": {"tissue": False}}


def compile_variant(variant: str, define: dict | None = None):
    return fb.compile(MODEL_FILES[variant], define=DEFINES[variant] if define is None else define)


def joint_states(model) -> dict:
    """The state of each joint's flexion coordinate (minus the flexion angle in both variants), and the
    3-D MCP's ab/adduction."""
    if "MCP_r.spring.q" in model.state_names:  # planar Rotation
        return {j: f"{j}_r.spring.q" for j in JOINTS}
    states = {j: f"{j}_r.th.q" for j in JOINTS}
    states["abd"] = "MCP_r.ps.q"
    return states


def posture_params(posture) -> dict:
    """The specimen set in `posture` (degrees of flexion, MCP, PIP, DIP)."""
    return {f"th_{j}0": math.radians(a) for j, a in zip(JOINTS, posture)}


def hold(model, posture) -> dict:
    """fixed= of Model.steady_state: the joints held at `posture` (and the 3-D MCP at 0 ab/adduction)."""
    states = joint_states(model)
    fixed = {states[j]: -math.radians(a) for j, a in zip(JOINTS, posture)}
    if "abd" in states:
        fixed[states["abd"]] = 0.0
    return fixed


def experiment_params(posture, load: str, params: dict | None = None) -> dict:
    return {**FRICTIONLESS, **posture_params(posture), **LOADS[load], **(params or {})}


# The guess of a held steady state: the loads ramped on over 50 ms with the joints made stiff springs about
# the posture (k 1000 N m/rad, near-critical damping 2 sqrt(k J) for the bones' ~1e-5 kg m^2), simulated to
# 0.6 s: the strings taut and the end of each loaded tendon moved, the conserved quantities exact (a
# simulation keeps them), the joints within ~0.05 mrad of the posture.  (With k 100 the joints were
# ~0.5 mrad off and some slow mode was still settling at 0.6 s: at (0, 30, 30) under EDC the Jacobian
# there had singular values spread over 1e-8.5 .. 1e-13 of its largest, so the count of conserved
# quantities (analysis.conserved_directions, a threshold at 1e-10) was 24 instead of the 28 found at the
# solution, and the held solve left the branch once the tissue's force sums were added in another order.
# With k 1000, or the same springs run to 1.2 s, the count is 28 and the held state is main's to 1e-8.)
# (From the unloaded initial state every string is slack and Newton has no tension to work with.)  The held network has more than one equilibrium (a band taut or slack, a node
# on either side of a crest): the one wanted is the one the loading reaches, so a held steady state is
# accepted only near the guess run's slip forces (within ACCEPT), else solved again in more steps.
GUESS_JOINT = {"k": 1000.0, "b": 0.2}
GUESS_RUN = {"t_ramp": 0.05, "t_end": 0.6}
HOLD_STEPS = (1, 4, 16)
ACCEPT = 0.05  # relative change of T_TE and T_ES from the guess run's (measured: < 1e-3 on the branch)


def guess_run(model, params: dict, posture):
    stiff = {f"{kind}_{j}": value for j in JOINTS for kind, value in GUESS_JOINT.items()}
    stiff |= {f"rest_{j}": math.radians(a) for j, a in zip(JOINTS, posture)}
    return model.simulate(t_eval=[0.0, GUESS_RUN["t_end"]], params={**params, **stiff, "t_ramp": GUESS_RUN["t_ramp"]},
                          rtol=1e-8, atol=1e-10, max_steps=10**6)


def held_split(model, posture, load: str, params: dict | None = None):
    """The steady state of the finger held in `posture` under LOADS[load] (a SteadyState), on the branch
    the loading reaches."""
    p = experiment_params(posture, load, params)
    guess = guess_run(model, p, posture)
    loaded = {slip: float(guess[slip][-1]) for slip in ("T_TE", "T_ES")}
    why = "no held steady state near the loaded finger"
    for steps in HOLD_STEPS:
        try:
            ss = model.steady_state(params=p, guess=guess, t=GUESS_RUN["t_end"], fixed=hold(model, posture),
                                    steps=steps)
        except fb.SteadyStateError as exc:
            why = str(exc)
            continue
        if all(abs(ss[slip] - value) <= ACCEPT * abs(value) + 1e-3 for slip, value in loaded.items()):
            return ss
        why = (f"the held steady state in {steps} step(s) is on another branch: T_TE {ss['T_TE']:.4g}, T_ES "
               f"{ss['T_ES']:.4g} N, loaded {loaded['T_TE']:.4g}, {loaded['T_ES']:.4g} N")
    raise fb.SteadyStateError(f"posture {posture}, load {load}: {why}", math.nan)


def split_table(model, params: dict | None = None, postures=POSTURES, loads=tuple(LOADS)) -> list[dict]:
    """One row per posture and load: the slip forces, their ratio and what holds the joints."""
    rows = []
    for posture in postures:
        for load in loads:
            row = {"MCP_deg": posture[0], "PIP_deg": posture[1], "DIP_deg": posture[2], "load": load}
            try:
                ss = held_split(model, posture, load, params)
            except fb.FingerbgError as exc:
                rows.append(row | {"T_TE": math.nan, "T_ES": math.nan, "TE_per_ES": math.nan, "error": str(exc)[:120]})
                continue
            applied = sum(LOADS[load].values())
            row |= {"T_TE": ss["T_TE"], "T_ES": ss["T_ES"], "TE_per_ES": ss["T_TE"] / ss["T_ES"],
                    "slips_per_applied": (ss["T_TE"] + ss["T_ES"]) / applied, "residual": ss.residual_norm}
            row |= {f"M_hold_{j}": ss.holding[s] for j, s in joint_states(model).items() if j in JOINTS}
            rows.append(row)
    names = list(dict.fromkeys(k for r in rows for k in r))  # every row with every column (NaN: not solved)
    return [{k: r.get(k, "" if k == "error" else math.nan) for k in names} for r in rows]


def fit_data(model, postures=FIT_POSTURES, start: dict | None = None) -> list[dict]:
    """The fit's experiments: TE_per_ES = 1.7 in each posture under each load; each guess run made at the
    fit's `start` values (the held state there, not at the file's values)."""
    data = []
    for posture in postures:
        for load in LOADS:
            params = experiment_params(posture, load)
            data.append({"TE_per_ES": RATIO, "params": params, "fixed": hold(model, posture),
                         "guess": guess_run(model, params | (start or {}), posture)})
    return data


def calibrate(model, fitted=FITTED, postures=FIT_POSTURES, neutral: bool = False, jacobian: str = "sensitivities",
              **options):
    """fingerbg_compiler.fit of `fitted` (bounds 0.1 EA .. 10 EA, finger.bg) to Lee's ratio, from the
    file's values (or, `neutral`, from EA for every band: the fit as first made): a FitResult.  The
    Jacobian from the held steady states' sensitivities (the same fit as by finite differences, in a
    quarter of the CPU time: bench/results/fit_finger.md)."""
    EA = model.defaults["EA"]
    bounds = {name: (0.1 * EA, 10 * EA, EA if neutral else model.defaults[name]) for name in fitted}
    start = {name: spec[2] for name, spec in bounds.items()}
    return fb.fit(model, fit_data(model, postures, start), bounds, kind="steady_state", weights=1 / RATIO_SIGMA,
                  t=GUESS_RUN["t_end"], jacobian=jacobian, **options)


# The tissue (finger.bg, table joints): Lee's (L2) and (L3) compare postures, which fit()'s data (one output
# per experiment) cannot say, so its stiffnesses are fitted by scipy.optimize.least_squares to four numbers
# of those statements, under EDC 4 N: T_TE/T_ES = 1.7 at IP 0 and at IP 60 deg (MCP 0; L1), T_TE at IP 60 =
# TISSUE_IP_FALL x T_TE at IP 0 (L2: "falls"; a 15 % fall, chosen to stand clear of the solver's 1e-3), and
# T_TE at MCP 45 = TISSUE_MCP_FALL x T_TE at MCP 0 (IP 0; L3: "more than 30 %"; 40 % chosen).  The recruitment
# exponent is one for CT and TR; SB's is fixed (its one statement fixes one number).
TISSUE_FITTED = ("tis_SB.k", "tis_CT.k", "tis_TR.k", "tis_CT.n_rec")  # tis_TR.n_rec = tis_CT.n_rec
TISSUE_BOUNDS = {"tis_SB.k": (2e2, 2e4), "tis_CT.k": (1e3, 1e5), "tis_TR.k": (1e3, 1e5), "tis_CT.n_rec": (1.0, 8.0)}
TISSUE_IP_FALL = 0.85
TISSUE_MCP_FALL = 0.60
TISSUE_POSTURES = {"ext": (0, 0, 0), "ip60": (0, 60, 60), "mcp45": (45, 0, 0)}


def tissue_params(x) -> dict:
    values = dict(zip(TISSUE_FITTED, x))
    return values | {"tis_TR.n_rec": values["tis_CT.n_rec"]}


def tissue_residuals(model, x, log=print) -> np.ndarray:
    params = tissue_params(x)
    try:
        ss = {k: held_split(model, posture, "EDC", params) for k, posture in TISSUE_POSTURES.items()}
    except fb.FingerbgError as exc:
        log(f"   {params}: not solved ({str(exc)[:80]})")
        return np.full(4, 10.0)
    ratio = {k: s["T_TE"] / max(s["T_ES"], 1e-6) for k, s in ss.items()}
    r = np.array([(ratio["ext"] - RATIO) / RATIO_SIGMA, (ratio["ip60"] - RATIO) / RATIO_SIGMA,
                  (ss["ip60"]["T_TE"] / ss["ext"]["T_TE"] - TISSUE_IP_FALL) / 0.05,
                  (ss["mcp45"]["T_TE"] / ss["ext"]["T_TE"] - TISSUE_MCP_FALL) / 0.05])
    log(f"   {({k: round(v, 4) for k, v in params.items()})}: residuals {np.round(r, 3)}", flush=True)
    return r


def calibrate_tissue(model, max_nfev: int = 60):
    """least_squares of TISSUE_FITTED (log k) to Lee's statements, from the file's values: (x, result)."""
    from scipy.optimize import least_squares

    def unpack(z):
        return [math.exp(v) if name.endswith(".k") else v for name, v in zip(TISSUE_FITTED, z)]

    def pack(values):
        return [math.log(v) if name.endswith(".k") else v for name, v in zip(TISSUE_FITTED, values)]

    lo = pack([TISSUE_BOUNDS[n][0] for n in TISSUE_FITTED])
    hi = pack([TISSUE_BOUNDS[n][1] for n in TISSUE_FITTED])
    z0 = np.clip(pack([model.defaults[n] for n in TISSUE_FITTED]), lo, hi)
    result = least_squares(lambda z: tissue_residuals(model, unpack(z)), z0, bounds=(lo, hi), diff_step=1e-3,
                           max_nfev=max_nfev, x_scale=1.0)
    return tissue_params(unpack(result.x)), result


def overshoot(model, params: dict | None = None, load: float = OVERSHOOT_LOAD, t_end: float = 0.6) -> dict:
    """The largest excursion past its range-of-motion limit of each joint [deg] (negative: inside) with
    `load` on each single tendon (ramped over 0.1 s, held to t_end), by tendon."""
    d = {**model.defaults, **(params or {})}
    out = {}
    for tendon in TENDONS:
        run = model.simulate(t_eval=np.linspace(0, t_end, 121), params={**(params or {}), f"F_{tendon}": load,
                                                                          "t_ramp": 0.1},
                             rtol=1e-6, atol=1e-9, max_steps=10**6)
        out[tendon] = {j: math.degrees(max(float(np.max(run[f"theta_{j}"])) - d[f"flex_{j}"],
                                           float(np.max(-run[f"theta_{j}"])) - d[f"ext_{j}"])) for j in JOINTS}
    return out


def write_rows(rows: list[dict], path: Path) -> Path:
    names = list(dict.fromkeys(k for r in rows for k in r))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    return path


def report(variant: str, model, out: Path, do_fit: bool, neutral: bool = False, max_nfev: int | None = None,
           jacobian: str = "sensitivities", tissue: bool = False) -> dict:
    summary = {"variant": variant}
    if do_fit and tissue:
        began = time.perf_counter()
        values, result = calibrate_tissue(model, max_nfev=max_nfev or 60)
        summary |= {"tissue_fit": values, "fit_seconds": time.perf_counter() - began}
        print(f"[{variant}] tissue: {values} ({result.nfev} evaluations, residuals {np.round(result.fun, 3)}); "
              f"the table below is at the file's values", flush=True)
    elif do_fit:
        began = time.perf_counter()
        result = calibrate(model, neutral=neutral, max_nfev=max_nfev, jacobian=jacobian)
        summary["fit"] = result
        summary["fit_seconds"] = time.perf_counter() - began
        print(f"[{variant}] {result}", flush=True)
    rows = split_table(model)
    write_rows(rows, out / f"calibration_{variant}.csv")
    print(f"[{variant}] held postures (MCP, PIP, DIP deg), load: T_TE, T_ES [N], T_TE/T_ES", flush=True)
    for r in rows:
        print(f"   ({r['MCP_deg']:2d}, {r['PIP_deg']:2d}, {r['DIP_deg']:2d}) {r['load']:5s} {r['T_TE']:7.3f} "
              f"{r['T_ES']:7.3f}  {r['TE_per_ES']:6.3f}{'  ' + r['error'] if 'error' in r else ''}", flush=True)
    over = overshoot(model)
    worst = max((v, t, j) for t, by in over.items() for j, v in by.items())
    print(f"[{variant}] worst overshoot past a limit with {OVERSHOOT_LOAD:g} N on one tendon: {worst[0]:.2f} deg "
          f"({worst[2]} under {worst[1]})", flush=True)
    summary |= {"rows": rows, "overshoot": over, "worst_overshoot": worst}
    return summary


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", choices=("planar", "3d", "both"), default="both")
    p.add_argument("--out", type=Path, default=REPO / "results")
    p.add_argument("--no-fit", action="store_true", help="only the table and the overshoot at the file's values")
    p.add_argument("--neutral", action="store_true", help="start the fit at EA for every band (as first made; "
                   "planar: 40 evaluations, ~8 min on a loaded 2-core machine)")
    p.add_argument("--max-nfev", type=int, default=None, help="cap on the fit's evaluations")
    p.add_argument("--jacobian", choices=fb.fitting.JACOBIANS, default="sensitivities",
                   help="the fit's Jacobian (default: the steady states' sensitivities)")
    p.add_argument("--tissue", action="store_true", help="fit the retinacular tissue (calibrate_tissue) instead "
                   "of the band stiffnesses (planar: 15 evaluations, ~15 min on a loaded 2-core machine)")
    args = p.parse_args(argv)
    variants = ("planar", "3d") if args.variant == "both" else (args.variant,)
    return [report(v, compile_variant(v), args.out, not args.no_fit, args.neutral, args.max_nfev, args.jacobian,
                   args.tissue)
            for v in variants]


if __name__ == "__main__":
    main()
