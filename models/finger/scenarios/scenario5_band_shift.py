"""Scenario 5: a lateral-band hook moved palmarward: the change in PIP extension against the shift.

The lateral bands run dorsal to the PIP axis and help extend it; moved palmarward (towards and past
the axis, as in a boutonniere deformity) they extend it less, then flex it.  The hook position is a
model parameter (found by name, or given with --hook-param, which may be repeated to move both
bands).  One simulation per shift under the same extensor load; writes scenario5_band_shift.csv (one
row per shift), scenario5_shift_<mm>.csv (time series of the first, middle and last shift),
scenario5_band_shift.png and a finger drawing.

    python models/finger/scenarios/scenario5_band_shift.py [--variant planar|3d] [--max-shift 2] [--points 5]
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402

# parameter names taken for "lateral-band hook position", most specific first (whole-name matches)
_PATTERNS = (r"(?i)^(hook_)?LB_?\w*?_(y|dy|b|shift|palmar)$", r"(?i)^\w*lat(eral)?_?band\w*_(y|dy|b|shift|palmar)$",
             r"(?i)^\w*band\w*_(dy|shift|palmar)$")


def band_hook_parameters(parameters, free=None) -> list[str]:
    """Names of the lateral-band hook position parameters; `free` (if given) is the set of parameters
    whose default is a number (derived ones, like initial positions computed from them, are skipped)."""
    for pat in _PATTERNS:
        found = [p for p in parameters if re.search(pat, p) and (free is None or p in free)]
        if found:
            return found
    return []


def palmar_sign(name: str) -> float:
    """+1 if increasing the parameter moves the hook palmarward (a palmar shift or offset), -1 if the
    parameter is a dorsal (+y) coordinate or dorsal offset."""
    if re.search(r"(?i)palm", name):
        return 1.0
    return -1.0


def main(argv=None) -> dict:
    p = sc.parser(__doc__.splitlines()[0], t_end=0.5, dt=0.002)
    p.add_argument("--hook-param", action="append", default=None,
                   help="parameter of a lateral-band hook position (repeatable; default: found by name)")
    p.add_argument("--sign", type=float, default=None,
                   help="+1: the parameter grows palmarward, -1: it grows dorsalward (default from its name)")
    p.add_argument("--scale", type=float, default=1.0, help="parameter units per metre of shift [1: metres]")
    p.add_argument("--max-shift", type=float, default=4.0, help="largest palmar shift [mm] (default 4)")
    p.add_argument("--points", type=int, default=5, help="number of shifts from 0 (default 5)")
    p.add_argument("--F-EDC", type=float, default=4.0)
    p.add_argument("--F-EIP", type=float, default=3.0)
    p.add_argument("--F-LUM", type=float, default=1.0)
    p.add_argument("--F-DI", type=float, default=1.0)
    p.add_argument("--F-PI", type=float, default=1.0)
    p.add_argument("--t-ramp", type=float, default=0.2)
    args = p.parse_args(argv)
    with sc.Timer() as timer:
        finger = sc.setup(args)
        free = {q.name for q in finger.model.equations.parameters if not q.default.free_symbols}
        hooks = args.hook_param or band_hook_parameters(finger.parameters, free)
        if not hooks:
            raise SystemExit("error: the model has no parameter for a lateral-band hook position (looked for names "
                             "like LB*_y, lateral_band*shift); pass --hook-param NAME")
        finger.check_params({h: 0 for h in hooks})
        defaults = finger.defaults()
        signs = {h: (args.sign if args.sign is not None else palmar_sign(h)) for h in hooks}
        sc.log("lateral-band hook parameter(s): " + ", ".join(
            f"{h} (default {defaults[h]:g}, {'+' if signs[h] > 0 else '-'} = palmar)" for h in hooks))
        load = finger.zero_forces() | {"t_ramp": args.t_ramp, "F_EDC": args.F_EDC, "F_EIP": args.F_EIP,
                                       "F_LUM": args.F_LUM, "F_DI": args.F_DI, "F_PI": args.F_PI}
        shifts_mm = np.linspace(0.0, args.max_shift, max(args.points, 2))
        keep = {0, len(shifts_mm) // 2, len(shifts_mm) - 1}
        rows, kept = [], {}
        for i, s in enumerate(shifts_mm):
            moved = {h: defaults[h] + signs[h] * args.scale * s * 1e-3 for h in hooks}
            r = finger.simulate(args.t_end, load | moved)
            row = {"shift_mm": float(s)} | {h: v for h, v in moved.items()}
            ok = not sc.failed(r)  # a failed run: its final values are NaN, t_reached says where it stopped
            row |= {f"theta_{j}_deg": sc.deg(sc.final(r, f"theta_{j}")) if ok else float("nan") for j in sc.JOINTS}
            row |= {n: sc.final(r, n) if ok else float("nan") for n in sc.tension_names(r)}
            row["t_reached"] = float(r.t[-1])
            rows.append(row)
            if i in keep:
                kept[f"shift {s:.2f} mm"] = r
                sc.write_csv(r, finger.file(f"scenario5_shift_{s:.2f}mm.csv"))
        pip0 = rows[0]["theta_PIP_deg"]
        for row in rows:
            row["PIP_extension_change_deg"] = -(row["theta_PIP_deg"] - pip0)  # + = more extension than unshifted
        sc.write_table(rows, finger.file("scenario5_band_shift.csv"))
        _plot(rows, finger.file("scenario5_band_shift.png"))
        sc.draw_finger(finger, kept, finger.file("scenario5_band_shift_finger.png"), n=3, title="finger")
    shifts = np.array([r["shift_mm"] for r in rows])
    change = np.array([r["PIP_extension_change_deg"] for r in rows])
    good = np.isfinite(change)
    slope = float(np.polyfit(shifts[good], change[good], 1)[0]) if good.sum() > 1 else float("nan")
    summary = {"hook_parameters": hooks, "shift_mm": shifts.tolist(), "PIP_extension_change_deg": change.tolist(),
               "theta_PIP_deg": [r["theta_PIP_deg"] for r in rows], "slope_deg_per_mm": slope, "rows": rows,
               "runtime_s": timer.seconds, "variant": finger.variant}
    sc.log(f"\nScenario 5 ({finger.variant}): {', '.join(hooks)} moved palmarward by 0 .. {args.max_shift:g} mm; "
           f"load EDC {args.F_EDC:g}, EIP {args.F_EIP:g}, LUM {args.F_LUM:g}, DI {args.F_DI:g}, PI {args.F_PI:g} N")
    sc.log("   shift [mm]  PIP [deg]  change of PIP extension [deg]  MCP [deg]  DIP [deg]")
    for r in rows:
        sc.log(f"   {r['shift_mm']:9.2f}  {r['theta_PIP_deg']:9.2f}  {r['PIP_extension_change_deg']:29.2f}  "
               f"{r['theta_MCP_deg']:9.2f}  {r['theta_DIP_deg']:9.2f}")
    sc.log(f"  PIP extension changes by {slope:.2f} deg per mm of palmar shift (least squares)")
    sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


def _plot(rows, path):
    plt = sc.plt
    s = [r["shift_mm"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax1.plot(s, [r["PIP_extension_change_deg"] for r in rows], "o-", color="C1")
    ax1.axhline(0, color="0.5", lw=0.8)
    ax1.set_xlabel("palmar shift of the lateral-band hook [mm]")
    ax1.set_ylabel("change of PIP extension [deg] (+ more extended)")
    ax1.set_title("PIP extension against the band shift")
    for j in sc.JOINTS:
        ax2.plot(s, [r[f"theta_{j}_deg"] for r in rows], "o-", label=j)
    ax2.set_xlabel("palmar shift [mm]")
    ax2.set_ylabel("final angle [deg] (+ flexion)")
    ax2.legend(fontsize=8)
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    return sc.save(fig, path)


if __name__ == "__main__":
    main()
