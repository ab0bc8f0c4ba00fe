"""Scenario 6: the extensor force split across postures: T_TE/T_ES and the slip forces against the IP angle.

Lee et al. 2008 (J Biomech Eng 130:051014) held cadaver index fingers in a set of postures and loaded
EDC and EIP with a constant force: the terminal : central slip force ratio stayed at about 1.7 : 1,
and the force reaching each slip fell as the IP joints flexed.  Here the finger is held the same way
(models/finger/calibrate.py's `held_split`: the specimen set in the posture, frictionless, the joints
held by Model.steady_state(fixed=...); the finger with its retinacular tissue, finger.bg's define tissue) at IP angles (PIP = DIP) from 0 to --ip-max, with the MCP at
each --mcp angle, under EDC alone, EIP alone and both (4 N each).  Writes scenario6_split_<variant>.csv
(one row per posture and load) and scenario6_split_<variant>.png, for both variants unless --variant
is given.

    python models/finger/scenarios/scenario6_split.py [--variant planar|3d] [--ip-max 60] [--points 7] [--mcp 0 45]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import calibrate  # noqa: E402
import scenario_common as sc  # noqa: E402


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = sc.parser(__doc__.splitlines()[0], t_end=0.0, dt=0.0)
    p.add_argument("--ip-max", type=float, default=60.0, help="largest IP flexion [deg] (default 60)")
    p.add_argument("--points", type=int, default=7, help="IP angles from 0 (default 7)")
    p.add_argument("--mcp", type=float, nargs="+", default=[0.0, 45.0], help="MCP flexion angles [deg] (default 0 45)")
    args = p.parse_args(argv)
    variants = [args.variant] if any(a.startswith("--variant") for a in argv) else ["planar", "3d"]
    summary = {}
    for variant in variants:
        args.variant = variant
        with sc.Timer() as timer:
            finger = sc.setup(args, define=calibrate.DEFINES[variant] if args.model is None else None)
            ips = np.linspace(0.0, args.ip_max, max(args.points, 2))
            postures = [(float(m), float(a), float(a)) for m in args.mcp for a in ips]
            rows = calibrate.split_table(finger.model, postures=postures)
            sc.write_table(rows, finger.file(f"scenario6_split_{finger.variant}.csv"))
            _plot(rows, finger.file(f"scenario6_split_{finger.variant}.png"), finger.variant)
        summary[finger.variant] = {"rows": rows, "runtime_s": timer.seconds}
        sc.log(f"\nScenario 6 ({finger.variant}): held postures, loads {', '.join(calibrate.LOADS)} (4 N each)")
        sc.log("   MCP  IP [deg]  load   T_TE [N]  T_ES [N]  T_TE/T_ES")
        for r in rows:
            sc.log(f"   {r['MCP_deg']:3.0f}  {r['PIP_deg']:7.1f}  {r['load']:5s} {r['T_TE']:8.3f}  {r['T_ES']:8.3f}  "
                   f"{r['TE_per_ES']:9.3f}")
        sc.log(f"  runtime {timer.seconds:.1f} s")
    return summary


def _plot(rows, path, variant):
    plt = sc.plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    ax1.axhspan(*calibrate.RATIO_BAND, color="0.9", label="accepted 1.4-2.0")
    ax1.axhline(calibrate.RATIO, color="0.5", lw=0.8, ls="--", label="Lee et al. 2008: 1.7")
    styles = {"EDC": "o-", "EIP": "s--", "both": "^:"}
    for k, mcp in enumerate(sorted({r["MCP_deg"] for r in rows})):
        for load, style in styles.items():
            sel = [r for r in rows if r["MCP_deg"] == mcp and r["load"] == load]
            ip = [r["PIP_deg"] for r in sel]
            ax1.plot(ip, [r["TE_per_ES"] for r in sel], style, color=f"C{k}", label=f"MCP {mcp:g}, {load}")
            if load == "both":
                ax2.plot(ip, [r["T_TE"] for r in sel], "o-", color=f"C{k}", label=f"T_TE, MCP {mcp:g}")
                ax2.plot(ip, [r["T_ES"] for r in sel], "s--", color=f"C{k}", label=f"T_ES, MCP {mcp:g}")
    ax1.set_xlabel("IP flexion (PIP = DIP) [deg]")
    ax1.set_ylabel("T_TE / T_ES")
    ax1.set_title(f"{variant}: terminal : central slip force")
    ax2.set_xlabel("IP flexion (PIP = DIP) [deg]")
    ax2.set_ylabel("slip force [N] (EDC and EIP, 4 N each)")
    ax2.set_title(f"{variant}: slip forces")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return sc.save(fig, path)


if __name__ == "__main__":
    main()
