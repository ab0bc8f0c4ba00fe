"""Scenario 3: the ratio of EDC to DI force swept at a fixed total: final T_ES and T_TE against the ratio.

The extensor network "computes": how much of the tension reaches the PIP through the central slip
(T_ES) and the DIP through the terminal extensor (T_TE) depends on the share of the long extensor
(EDC) against the interosseous (DI).  One simulation per point; the share s = F_EDC/(F_EDC + F_DI)
runs from 0 (DI only) to 1 (EDC only) at fixed F_EDC + F_DI.  Writes scenario3_ratio_sweep.csv (one
row per point: share, ratio F_EDC/F_DI, final tensions and angles), scenario3_ratio_sweep.png and,
for the first, middle and last point, the time series scenario3_share_<s>.csv and a finger drawing.
The points run together as one ensemble (`Model.simulate_many`, one thread per core).

    python models/finger/scenarios/scenario3_ratio_sweep.py [--variant planar|3d] [--total 6] [--points 9]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402


def main(argv=None) -> dict:
    p = sc.parser(__doc__.splitlines()[0], t_end=0.4, dt=0.002)
    p.add_argument("--total", type=float, default=6.0, help="F_EDC + F_DI [N] (default 6)")
    p.add_argument("--points", type=int, default=9, help="number of shares from 0 to 1 (default 9)")
    p.add_argument("--t-ramp", type=float, default=0.15, help="ramp time of the forces [s]")
    args = p.parse_args(argv)
    with sc.Timer() as timer:
        finger = sc.setup(args)
        shares = np.linspace(0.0, 1.0, max(args.points, 2))
        keep = {0, len(shares) // 2, len(shares) - 1}
        runs = _sweep(finger, shares, args)  # every point at once, one thread per core
        final = runs.final()
        rows, kept = [], {}
        for i, s in enumerate(shares):
            r = _result(runs, i)
            row = {"share_EDC": float(s), "ratio_EDC_DI": float(s / (1 - s)) if s < 1 else float("inf"),
                   "F_EDC": s * args.total, "F_DI": (1 - s) * args.total}
            ok = not sc.failed(r)  # a failed run: its final values are NaN, t_reached says where it stopped
            row |= {n: float(final[n][i]) if ok else float("nan") for n in sc.tension_names(r)}
            row |= {f"theta_{j}_deg": sc.deg(float(final[f"theta_{j}"][i])) if ok else float("nan") for j in sc.JOINTS}
            row["t_reached"] = float(r.t[-1])
            rows.append(row)
            if i in keep:
                label = f"share {s:.2f}"
                kept[label] = r
                sc.write_csv(r, finger.file(f"scenario3_share_{s:.2f}.csv"))
        sc.write_table(rows, finger.file("scenario3_ratio_sweep.csv"))
        _plot(rows, finger.file("scenario3_ratio_sweep.png"), args.total)
        sc.draw_finger(finger, kept, finger.file("scenario3_ratio_sweep_finger.png"), n=3, title="finger")
    share = np.array([r["share_EDC"] for r in rows])
    t_es = np.array([r.get("T_ES", np.nan) for r in rows])
    t_te = np.array([r.get("T_TE", np.nan) for r in rows])
    with np.errstate(invalid="ignore", divide="ignore"):
        es_fraction = t_es / (t_es + t_te)
    summary = {"share_EDC": share.tolist(), "ratio_EDC_DI": [r["ratio_EDC_DI"] for r in rows],
               "T_ES": t_es.tolist(), "T_TE": t_te.tolist(), "ES_fraction": es_fraction.tolist(),
               "rows": rows, "runtime_s": timer.seconds, "variant": finger.variant, "total": args.total}
    sc.log(f"\nScenario 3 ({finger.variant}): F_EDC + F_DI = {args.total:g} N, {len(rows)} points, "
           f"ramp {args.t_ramp:g} s, t_end {args.t_end:g} s (final values)")
    sc.log("   share EDC  EDC/DI   T_ES [N]  T_TE [N]  T_ES/(T_ES+T_TE)  PIP [deg]  DIP [deg]")
    for r, f in zip(rows, es_fraction):
        sc.log(f"   {r['share_EDC']:8.3f} {r['ratio_EDC_DI']:7.3g}  {r.get('T_ES', np.nan):8.3f}  "
               f"{r.get('T_TE', np.nan):8.3f}  {f:16.3f}  {r['theta_PIP_deg']:9.2f}  {r['theta_DIP_deg']:9.2f}")
    sc.log(f"  T_ES over the sweep: {np.nanmin(t_es):.3g} .. {np.nanmax(t_es):.3g} N; T_TE: "
           f"{np.nanmin(t_te):.3g} .. {np.nanmax(t_te):.3g} N; T_ES share from {es_fraction[0]:.3f} (DI only) "
           f"to {es_fraction[-1]:.3f} (EDC only)")
    sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


def _sweep(finger, shares, args):
    """One run per share with Model.simulate_many; a failed run keeps its rows up to the failure."""
    params = [finger.check_params(finger.zero_forces() | {"t_ramp": args.t_ramp, "F_EDC": s * args.total,
                                                          "F_DI": (1 - s) * args.total}) for s in shares]
    runs = finger.model.simulate_many(params, t_end=args.t_end, dt=min(args.dt, args.t_end / 10), rtol=args.rtol,
                                      atol=args.atol, max_steps=500_000, progress=False)
    for error in runs.errors:
        shown = {k: v for k, v in error.params.items() if v}
        sc.log(f"WARNING: simulation failed with {shown}: {error.error}; keeping its rows up to the failure")
    return runs


def _result(runs, i: int):
    """Run i as a Result; a failed one cut at its last row (with stats["failure"], as sc.failed reads)."""
    r = runs.result(i)
    if runs.ok[i]:
        return r
    rows = int(np.isfinite(r.states).all(axis=1).sum())
    failure = next(str(e.error) for e in runs.errors if e.run == i)
    if rows < 2:
        raise SystemExit(f"error: simulation failed with {runs.params.run(i)}: {failure}")
    return sc.Result(r.t[:rows], r.state_names, r.output_names, r.states[:rows], r.outputs[:rows],
                     {"failure": failure}, r.parameters)


def _plot(rows, path, total):
    plt = sc.plt
    share = [r["share_EDC"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    for name in ("T_ES", "T_TE"):
        if name in rows[0]:
            ax1.plot(share, [r[name] for r in rows], "o-", label=name)
    others = [n for n in rows[0] if n.startswith("T_") and n not in ("T_ES", "T_TE", "T_EDC", "T_DI")
              and max(abs(r[n]) for r in rows) > 1e-9]
    for name in others:
        ax1.plot(share, [r[name] for r in rows], ".--", lw=0.8, alpha=0.6, label=name)
    ax1.set_ylabel("final tension [N]")
    ax1.set_title(f"F_EDC + F_DI = {total:g} N: tension to the PIP (T_ES) and the DIP (T_TE)")
    ax1.grid(True, alpha=0.3)
    ax1.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    for j in sc.JOINTS:
        ax2.plot(share, [r[f"theta_{j}_deg"] for r in rows], "o-", label=j)
    ax2.set_xlabel("share of EDC, F_EDC/(F_EDC + F_DI)   (0: DI only, 1: EDC only)")
    ax2.set_ylabel("final angle [deg] (+ flexion)")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=8)
    top = ax1.secondary_xaxis("top", functions=(lambda s: s, lambda s: s))
    ticks = [s for s in share if s < 1][:: max(1, len(share) // 5)]
    top.set_xticks(ticks)
    top.set_xticklabels([f"{s / (1 - s):.2g}" for s in ticks])
    top.set_xlabel("F_EDC / F_DI")
    return sc.save(fig, path)


if __name__ == "__main__":
    main()
