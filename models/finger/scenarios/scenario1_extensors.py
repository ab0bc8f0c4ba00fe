"""Scenario 1: the long extensors (EDC + EIP) pulled with a ramped force.

Expected (finger_model.md, "Behaviour a correct model shows"): MCP and PIP extend together,
DIP least.  Writes scenario1_extensors.csv (all states and outputs) and scenario1_extensors_*.png
(joint angles, tensions, hook/node trajectories, the finger at five instants).

    python models/finger/scenarios/scenario1_extensors.py [--variant planar|3d] [--F-EDC 4] [--F-EIP 3]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import scenario_common as sc  # noqa: E402


def main(argv=None) -> dict:
    p = sc.parser(__doc__.splitlines()[0], t_end=0.6, dt=0.002)
    p.add_argument("--F-EDC", type=float, default=4.0, help="EDC force [N] (default 4, ~10%% of max)")
    p.add_argument("--F-EIP", type=float, default=3.0, help="EIP force [N] (default 3)")
    p.add_argument("--t-ramp", type=float, default=0.2, help="ramp time of the forces [s]")
    args = p.parse_args(argv)
    with sc.Timer() as timer:
        finger = sc.setup(args)
        params = finger.zero_forces() | {"F_EDC": args.F_EDC, "F_EIP": args.F_EIP, "t_ramp": args.t_ramp}
        r = finger.simulate(args.t_end, params)
        files = sc.standard_outputs(finger, r, "scenario1_extensors", f"EDC {args.F_EDC:g} N + EIP {args.F_EIP:g} N")
        angles = {j: sc.final(r, f"theta_{j}") - float(r[f"theta_{j}"][0]) for j in sc.JOINTS}
        extension = {j: -a for j, a in angles.items()}  # + = extension
        order = sorted(extension, key=extension.get, reverse=True)
    summary = {"final_deg": {j: sc.deg(sc.final(r, f"theta_{j}")) for j in sc.JOINTS},
               "extension_deg": {j: sc.deg(v) for j, v in extension.items()},
               "order_of_extension": order,
               "dip_least": order[-1] == "DIP",
               "mcp_pip_extend": extension["MCP"] > 0 and extension["PIP"] > 0,
               "tensions_final": {n: sc.final(r, n) for n in sc.main_tension_names(r)},
               "E_total": sc.final(r, "E_total") if "E_total" in r else float("nan"),
               "failure": r.stats.get("failure"), "t_reached": float(r.t[-1]),
               "runtime_s": timer.seconds, "files": [str(f) for f in files], "variant": finger.variant}
    sc.log(f"\nScenario 1 ({finger.variant}): EDC {args.F_EDC:g} N + EIP {args.F_EIP:g} N, ramp {args.t_ramp:g} s, "
           f"t_end {args.t_end:g} s")
    for j in sc.JOINTS:
        sc.log(f"  {j}: final angle {summary['final_deg'][j]:8.2f} deg (+ flexion), "
               f"extension {summary['extension_deg'][j]:8.2f} deg")
    sc.log(f"  largest to smallest extension: {' > '.join(order)}; MCP and PIP extend: "
           f"{summary['mcp_pip_extend']}; DIP least: {summary['dip_least']}")
    sc.log("  final tensions: " + ", ".join(f"{n} {v:.3g}" for n, v in summary["tensions_final"].items()))
    if summary["failure"]:
        sc.log(f"  NOTE: the run stopped at t = {r.t[-1]:.4g} s ({summary['failure']}); values are at that time")
    sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


if __name__ == "__main__":
    main()
