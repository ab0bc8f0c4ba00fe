"""Compile time against model size: a chain of N planar links hung from ground.

Each link is a `PlanarBody2` (two body points); consecutive links are joined by a stiff
translational coupling at their points and a rotational coupling (passive joint moment with
range-of-motion limits, exact switching off: smooth exponentials).  The chain for N links has
about 10 N states.  For each N this script writes the model, compiles it with an empty cache
(cold) and once more (warm), and records the time of each stage: front end (parse, flatten,
causality, equations with the analytic Jacobian), C generation, C compiler, and the size of
the generated C.  Results: bench/results/compile_scaling.md and .json.

    python bench/chain.py [N ...]        (default 1 2 4 8 16 32 64)
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"


def chain_model(n: int) -> str:
    lines = ["fingerbg 1", f'import "{ROOT / "models" / "lib" / "planar" / "body.bg"}"',
             f'import "{ROOT / "models" / "lib" / "planar" / "coupling.bg"}"',
             "param L = 0.05 [m]", "param m = 0.01 [kg]", "param k = 1e5 [N/m]", "param c = 5 [N*s/m]",
             "Sf gx(f = 0)", "Sf gy(f = 0)"]
    for i in range(1, n + 1):
        lines += [f"PlanarBody2 link{i}(m = m, J = m*L^2/12, a1 = 0, b1 = L/2, a2 = 0, b2 = -L/2, "
                  f"y0 = -L*({i} - 0.5), theta0 = 0)",
                  f"Translation t{i}(k = k, c = c)",
                  f"1 w{i}",
                  f"w{i} -> link{i}.w",
                  f"t{i}.bx -> link{i}.p1x", f"t{i}.by -> link{i}.p1y"]
        if i == 1:
            lines += ["t1.ax -> gx", "t1.ay -> gy"]
        else:
            lines += [f"t{i}.ax -> link{i - 1}.p2x", f"t{i}.ay -> link{i - 1}.p2y",
                      f"Rotation r{i}(k_theta = 0.05, b_theta = 1e-3)",
                      f"r{i}.wa -> w{i - 1}", f"r{i}.wb -> w{i}"]
    # close the free ends: the last link's lower point, and the first/last angular junctions
    lines += ["Free end_x", "Free end_y", f"end_x.a -> link{n}.p2x", f"end_y.a -> link{n}.p2y",
              "Se free_w1(e = 0)", "free_w1 -> w1"]
    lines += [f"output tip_y = link{n}.r_P2y"]
    return "\n".join(lines) + "\n"


def measure(n: int, workdir: Path) -> dict:
    from fingerbg_compiler.build import build_library
    from fingerbg_compiler.codegen import generate_c
    from fingerbg_compiler.model import analyse

    path = workdir / f"chain_{n}.bg"
    path.write_text(chain_model(n))
    start = time.perf_counter()
    front = analyse(path)
    t_front = time.perf_counter() - start
    start = time.perf_counter()
    source = generate_c(front.equations)
    t_codegen = time.perf_counter() - start
    cache = Path(tempfile.mkdtemp(prefix="fbg-cold-"))
    start = time.perf_counter()
    library = build_library(source, cache)
    t_build = time.perf_counter() - start
    return {"N": n, "states": len(front.equations.states), "assignments": len(front.equations.assignments),
            "jacobian_nnz": front.equations.jacobian.nnz, "c_lines": source.code.count("\n"),
            "front_s": t_front, "codegen_s": t_codegen, "c_compile_s": t_build,
            "cold_total_s": t_front + t_codegen + t_build, "cache_hit": library.from_cache}


def main() -> None:
    sizes = [int(a) for a in sys.argv[1:]] or [1, 2, 4, 8, 16, 32, 64]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            row = measure(n, Path(tmp))
            rows.append(row)
            print(json.dumps(row), flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "compile_scaling.json").write_text(json.dumps(rows, indent=2))
    lines = ["# Compile time against model size (chain of N planar links)", "",
             "Cold compile: model file to loaded library with an empty cache, one process, this machine.", "",
             "| N | states | assignments | Jacobian nnz | C lines | front end [s] | C generation [s] | "
             "C compiler [s] | total [s] | total / N [s] |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['N']} | {r['states']} | {r['assignments']} | {r['jacobian_nnz']} | {r['c_lines']} | "
                     f"{r['front_s']:.2f} | {r['codegen_s']:.2f} | {r['c_compile_s']:.2f} | "
                     f"{r['cold_total_s']:.2f} | {r['cold_total_s'] / r['N']:.3f} |")
    (OUT / "compile_scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
