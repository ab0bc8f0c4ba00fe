"""Scenario 2: FDP pulled alone, then with intrinsic (LUM, DI, PI) load: the order in which the joints flex.

Expected (finger_model.md): FDP alone flexes PIP first, then DIP, then MCP; with intrinsic load the
MCP flexes first.  A joint "flexes" when its angle first exceeds its angle in a passive run (the
resting tone only, which settles under gravity and the passive moments) by --threshold degrees, as
tests/test_finger.py measures it.  Writes scenario2_fdp_alone.csv, scenario2_fdp_intrinsic.csv (all states and outputs),
scenario2_flexion_order_angles.png (both runs), scenario2_flexion_order_finger.png and each run's
standard plots.

    python models/finger/scenarios/scenario2_flexion_order.py [--variant planar|3d] [--F-FDP 10]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402


def flexion(result, passive, joint: str) -> np.ndarray:
    """The joint's flexion beyond the passive run's at the same times."""
    return result[f"theta_{joint}"] - passive[f"theta_{joint}"]


def crossing_times(result, passive, threshold_rad: float) -> dict:
    """First time each joint's flexion beyond the passive run exceeds the threshold (None: never),
    interpolated between output times."""
    out = {}
    for j in sc.JOINTS:
        th = flexion(result, passive, j)
        above = np.nonzero(th >= threshold_rad)[0]
        if not len(above):
            out[j] = None
            continue
        k = int(above[0])
        if k == 0:
            out[j] = float(result.t[0])
        else:
            t0, t1, a0, a1 = result.t[k - 1], result.t[k], th[k - 1], th[k]
            out[j] = float(t0 + (threshold_rad - a0) * (t1 - t0) / (a1 - a0))
    return out


def half_times(result, passive) -> dict:
    """First time each joint has covered half of its final flexion beyond the passive run (None if it
    does not flex, i.e. ends less than 0.5 deg beyond it)."""
    out = {}
    for j in sc.JOINTS:
        th = flexion(result, passive, j)
        total = float(th[-1])
        if total < np.radians(0.5):
            out[j] = None
            continue
        k = int(np.nonzero(th >= 0.5 * total)[0][0])
        out[j] = float(result.t[k])
    return out


def flexion_order(times: dict) -> list[str]:
    crossed = [j for j in times if times[j] is not None]
    return sorted(crossed, key=lambda j: times[j])


def main(argv=None) -> dict:
    p = sc.parser(__doc__.splitlines()[0], t_end=0.6, dt=0.001)
    p.add_argument("--F-FDP", type=float, default=10.0, help="FDP force [N] (default 10, ~7%% of max)")
    p.add_argument("--F-LUM", type=float, default=2.0, help="lumbrical force in the second run [N]")
    p.add_argument("--F-DI", type=float, default=3.0, help="dorsal interosseous force in the second run [N]")
    p.add_argument("--F-PI", type=float, default=3.0, help="palmar interosseous force in the second run [N]")
    p.add_argument("--t-ramp", type=float, default=0.3, help="ramp time of the forces [s]")
    p.add_argument("--threshold", type=float, default=5.0, help="flexion threshold [deg] (default 5)")
    args = p.parse_args(argv)
    with sc.Timer() as timer:
        finger = sc.setup(args)
        base = finger.zero_forces() | {"t_ramp": args.t_ramp, "F_FDP": args.F_FDP}
        runs_params = {"FDP alone": base,
                       "FDP + intrinsics": base | {"F_LUM": args.F_LUM, "F_DI": args.F_DI, "F_PI": args.F_PI}}
        runs, summary_runs = {}, {}
        passive = finger.simulate(args.t_end, finger.zero_forces() | {"t_ramp": args.t_ramp})
        for (label, params), key in zip(runs_params.items(), ("fdp_alone", "fdp_intrinsic")):
            r = finger.simulate(args.t_end, params)
            runs[label] = r
            sc.write_csv(r, finger.file(f"scenario2_{key}.csv"))
            sc.plot_tensions(r, finger.file(f"scenario2_{key}_tensions.png"), f"{label}: tendon tensions")
            sc.plot_trajectories(finger, r, finger.file(f"scenario2_{key}_trajectories.png"), label)
            times = crossing_times(r, passive, np.radians(args.threshold))
            halves = half_times(r, passive)
            summary_runs[key] = {"label": label, "params": {k: v for k, v in params.items() if k.startswith("F_")},
                                 "crossing_time_s": times, "order": flexion_order(times),
                                 "half_time_s": halves, "failure": r.stats.get("failure"),
                                 "t_reached": float(r.t[-1]), "order_by_half_time": flexion_order(halves),
                                 "final_deg": {j: sc.deg(sc.final(r, f"theta_{j}")) for j in sc.JOINTS}}
        sc.plot_angles(runs, finger.file("scenario2_flexion_order_angles.png"),
                       f"FDP {args.F_FDP:g} N alone and with intrinsics")
        sc.draw_finger(finger, runs, finger.file("scenario2_flexion_order_finger.png"), title="finger")
    summary = {"threshold_deg": args.threshold, "runs": summary_runs, "runtime_s": timer.seconds,
               "variant": finger.variant}
    sc.log(f"\nScenario 2 ({finger.variant}): FDP {args.F_FDP:g} N, ramp {args.t_ramp:g} s, t_end {args.t_end:g} s; "
           f"threshold {args.threshold:g} deg of flexion beyond the passive run")
    for s in summary_runs.values():
        sc.log(f"  {s['label']} ({', '.join(f'{k} {v:g}' for k, v in s['params'].items() if v)}):")
        for j in sc.JOINTS:
            t = s["crossing_time_s"][j]
            h = s["half_time_s"][j]
            sc.log(f"    {j}: passes {args.threshold:g} deg at "
                   + (f"{1e3 * t:7.1f} ms" if t is not None else "  never ")
                   + ", half of its flexion at " + (f"{1e3 * h:7.1f} ms" if h is not None else "  never ")
                   + f", final {s['final_deg'][j]:7.2f} deg")
        sc.log(f"    order of flexion: {' -> '.join(s['order']) or '(no joint passed the threshold)'}"
               + (f"; first: {s['order'][0]}" if s["order"] else "")
               + f"; by half-time: {' -> '.join(s['order_by_half_time']) or '-'}")
        if s["failure"]:
            sc.log(f"    NOTE: the run stopped at t = {s['t_reached']:.4g} s ({s['failure']})")
    sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


if __name__ == "__main__":
    main()
