"""Scenario 4: hook friction on and off (mu_hook) under a load-unload cycle: tension hysteresis and W_diss.

The force at one tendon's proximal end (FDP by default) goes up in --steps equal steps to --F-max and
back down to 0.  The model's force law has no unloading profile (forces ramp to F over t_ramp and
hold), so the cycle is a chain of simulations: each step is a run with constant forces (t_ramp = 0)
started from the final state of the previous run (simulate(initial=..., t0=...)).  At the end of
each step (settled) the tension at the tendon's insertion is taken; with friction the loading and
unloading branches of "insertion tension against applied force" differ (a loop), without friction
they coincide.  Run once with mu_hook = --mu and once with mu_hook = 0.
Writes scenario4_mu_<mu>.csv (the chained time series of each run), scenario4_hook_friction.csv
(one row per step and run), scenario4_hook_friction.png (loops, time series, W_diss) and a finger drawing.

    python models/finger/scenarios/scenario4_hook_friction.py [--variant planar|3d] [--tendon FDP] [--mu 0.1]
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402


def insertion_tension(names, tendon: str) -> str:
    """The output with the tension of `tendon` at its insertion (distal end): T_<tendon>_ins (or
    _insertion, _dist, _distal), else the highest-numbered T_<tendon>_<k>, else the last T_<tendon>_*
    in output order, else T_<tendon> itself."""
    names = list(names)
    for suffix in ("ins", "insertion", "dist", "distal", "end"):
        if f"T_{tendon}_{suffix}" in names:
            return f"T_{tendon}_{suffix}"
    numbered = [(int(m.group(1)), n) for n in names if (m := re.fullmatch(rf"T_{tendon}_?(\d+)", n))]
    if numbered:
        return max(numbered)[1]
    others = [n for n in names if n.startswith(f"T_{tendon}_")]
    if others:
        return others[-1]
    return f"T_{tendon}"


def cycle(finger, base: dict, force: str, levels, step_time: float):
    """Chained constant-force runs; returns (joined Result, [(level, Result of the step), ...])."""
    runs, t0, initial = [], 0.0, None
    for level in levels:
        r = finger.simulate(t0 + step_time, base | {force: float(level)}, initial=initial, t0=t0, partial_ok=False)
        runs.append((float(level), r))
        t0, initial = float(r.t[-1]), sc.final_state(r)
    return sc.concatenate([r for _, r in runs]), runs


def main(argv=None) -> dict:
    p = sc.parser(__doc__.splitlines()[0], t_end=1.0, dt=0.002)
    p.add_argument("--tendon", default="FDP", help="tendon loaded (its F_<tendon>), default FDP")
    p.add_argument("--insertion", default=None, help="output with the insertion tension (default: discovered)")
    p.add_argument("--F-max", type=float, default=10.0, help="peak force [N] (default 10)")
    p.add_argument("--steps", type=int, default=5, help="steps up (and as many down), default 5")
    p.add_argument("--mu", type=float, default=None, help="mu_hook with friction (default: the model's, or 0.1)")
    p.add_argument("--hold", default="", help="other constant forces, e.g. F_EDC=1,F_DI=0.5")
    args = p.parse_args(argv)
    with sc.Timer() as timer:
        finger = sc.setup(args)
        force = f"F_{args.tendon}"
        names = finger.model.output_names
        ins = args.insertion or insertion_tension(names, args.tendon)
        applied = f"T_{args.tendon}" if f"T_{args.tendon}" in names else None
        if ins not in names:
            raise SystemExit(f"error: no output {ins!r} for the insertion tension of {args.tendon}")
        if ins == applied:
            sc.log(f"note: no separate insertion tension of {args.tendon} found; using {ins} (pass --insertion)")
        wd = sc.w_diss_name(finger.model.output_names + finger.model.state_names)
        if wd is None:
            sc.log("note: the model has no W_diss output; the dissipated work is not reported")
        mu_on = args.mu if args.mu is not None else (finger.defaults().get("mu_hook") or 0.1)
        base = finger.zero_forces() | {"t_ramp": 0.0}
        for item in filter(None, args.hold.split(",")):
            k, v = item.split("=")
            base[k.strip()] = float(v)
        n = max(args.steps, 1)
        up = args.F_max * np.arange(1, n + 1) / n
        levels = np.concatenate([up, up[::-1][1:], [0.0]])
        step_time = args.t_end / len(levels)
        rows, joined, loops = [], {}, {}
        for mu in (mu_on, 0.0):
            label = f"mu_hook {mu:g}"
            r, steps = cycle(finger, base | {"mu_hook": mu}, force, levels, step_time)
            joined[label] = r
            sc.write_csv(r, finger.file(f"scenario4_mu_{mu:g}.csv"))
            branch = ["load"] * n + ["unload"] * n
            pts = []
            for k, ((level, s), b) in enumerate(zip(steps, branch)):
                row = {"mu_hook": mu, "step": k + 1, "branch": b, "F_applied": level, "t": float(s.t[-1]),
                       "T_insertion": sc.final(s, ins), "W_diss": sc.final(s, wd) if wd else float("nan")}
                if applied:
                    row["T_applied"] = sc.final(s, applied)
                row |= {f"theta_{j}_deg": sc.deg(sc.final(s, f"theta_{j}")) for j in sc.JOINTS}
                rows.append(row)
                pts.append((level, row["T_insertion"], b))
            loops[label] = pts
        sc.write_table(rows, finger.file("scenario4_hook_friction.csv"))
        _plot(joined, loops, rows, ins, force, finger.file("scenario4_hook_friction.png"))
        sc.draw_finger(finger, joined, finger.file("scenario4_hook_friction_finger.png"),
                       times=[0, step_time * n, joined[f"mu_hook {mu_on:g}"].t[-1]], title="finger (0, peak, end)")
        sc.plot_tensions(joined[f"mu_hook {mu_on:g}"], finger.file("scenario4_hook_friction_tensions.png"),
                         f"mu_hook {mu_on:g}: tensions over the cycle")
    summary = {"tendon": args.tendon, "insertion_output": ins, "levels": levels.tolist(), "runs": {},
               "runtime_s": timer.seconds, "variant": finger.variant}
    sc.log(f"\nScenario 4 ({finger.variant}): {force} 0 -> {args.F_max:g} -> 0 N in {n}+{n} steps of "
           f"{1e3 * step_time:.0f} ms; insertion tension {ins}")
    for label, pts in loops.items():
        F = np.array([q[0] for q in pts])
        T = np.array([q[1] for q in pts])
        load, unload = T[:n], T[n:]
        # unloading at the same force levels as loading (all but the peak), and 0 at the end
        gap = np.array([unload[n - 2 - i] - load[i] for i in range(n - 1)]) if n > 1 else np.array([0.0])
        # the loop (0, 0) -> loading points -> unloading points (ends at F = 0), closed: shoelace area
        px, py = np.concatenate([[0.0], F]), np.concatenate([[0.0], T])
        area = 0.5 * float(np.dot(px, np.roll(py, -1)) - np.dot(py, np.roll(px, -1)))
        w = sc.final(joined[label], wd) if wd else float("nan")
        summary["runs"][label] = {"F": F.tolist(), "T_insertion": T.tolist(), "max_gap_N": float(np.max(np.abs(gap))),
                                  "loop_area_N2": abs(area), "W_diss_J": w,
                                  "T_insertion_at_peak": float(load[-1]), "T_insertion_after": float(unload[-1])}
        sc.log(f"  {label}: {ins} at peak {load[-1]:.3f} N ({100 * load[-1] / args.F_max:.1f} % of the applied), "
               f"after unloading {unload[-1]:.3f} N; largest unload-load gap at equal force "
               f"{np.max(np.abs(gap)):.3f} N; W_diss over the cycle {1e3 * w:.3f} mJ")
        sc.log("    load:   " + "  ".join(f"{f:.2f}->{t:.2f}" for f, t in zip(F[:n], load)))
        sc.log("    unload: " + "  ".join(f"{f:.2f}->{t:.2f}" for f, t in zip(F[n:], unload)))
    sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


def _plot(joined, loops, rows, ins, force, path):
    plt = sc.plt
    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    for (label, pts), c in zip(loops.items(), ("C3", "C0")):
        F = [0.0] + [q[0] for q in pts]
        T = [0.0] + [q[1] for q in pts]
        n = (len(pts) + 1) // 2
        axes[0].plot(F[: n + 1], T[: n + 1], "o-", color=c, label=f"{label}: load")
        axes[0].plot(F[n:], T[n:], "s--", color=c, mfc="none", label=f"{label}: unload")
    lim = max(q[0] for pts in loops.values() for q in pts)
    axes[0].plot([0, lim], [0, lim], ":", color="0.5", lw=0.8, label="insertion = applied")
    axes[0].set_xlabel(f"applied {force} [N]")
    axes[0].set_ylabel(f"{ins} at the end of each step [N]")
    axes[0].set_title("tension hysteresis")
    axes[0].legend(fontsize=7)
    for (label, r), c in zip(joined.items(), ("C3", "C0")):
        axes[1].plot(r.t, r[ins], color=c, label=f"{label}: {ins}")
        if f"T_{force[2:]}" in r and f"T_{force[2:]}" != ins:
            axes[1].plot(r.t, r[f"T_{force[2:]}"], color=c, lw=0.8, ls=":", label=f"{label}: T_{force[2:]}")
        wd = sc.w_diss_name(r)
        if wd:
            axes[2].plot(r.t, 1e3 * r[wd], color=c, label=label)
    axes[1].set_xlabel("t [s]")
    axes[1].set_ylabel("tension [N]")
    axes[1].set_title("tensions over the cycle")
    axes[1].legend(fontsize=7)
    axes[2].set_xlabel("t [s]")
    axes[2].set_ylabel("W_diss [mJ]")
    axes[2].set_title("dissipated work")
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return sc.save(fig, path)


if __name__ == "__main__":
    main()
