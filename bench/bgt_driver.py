"""BondGraphTools on the mass-spring-damper chain: runs INSIDE BondGraphTools' own venv (sympy 1.8,
numpy < 2, scipy < 1.12, scikits.odes 2.7.0), started by bench/bgt_chain.py as a subprocess, so the
benchmark's own process never imports BondGraphTools.  It imports nothing of fingerbg.

The chain is models/examples/mass_chain.bg drawn again in BondGraphTools, bond for bond: a wall
(Sf, f = 0) on the 0-junction f[1]; coupling i is a 0-junction f[i] (its force) feeding the mass's
1-junction v[i] and a 1-junction rel[i] of the relative velocity carrying the spring s[i] (C of
capacitance 1/k) and the damper d[i] (R); v[i-1] feeds f[i].  BondGraphTools writes every port
variable into its component and each bond as e_tail = e_head, f_tail = -f_head, so a 1-junction's
port on a bond pointing into it is `non_inverting`, on a bond pointing out `inverting`.

Simulation: BondGraphTools' `simulate()` has no tolerance argument; it is two steps, its residuals
(`_bondgraph_to_residuals`: the reduced constitutive relations lambdified) and scikits.odes' IDA.
Both are called here as simulate() calls them, with rtol and atol set.

    python bgt_driver.py '{"N": 5, "M": 1, "k": 100, "c": 0.5, "x0": 0.1, "t_end": 10, "dt": 0.01,
                           "rtol": 1e-6, "atol": 1e-8, "repeats": 3, "budget": 10}'

prints one JSON object: versions, build and simulation times, the state names and the final state.
"""
import json
import statistics
import sys
import time


def chain(n: int, mass: float, k: float, c: float):
    """The chain of n masses as a BondGraphTools model, with its springs and masses by index."""
    import BondGraphTools as bgt

    model = bgt.new(name=f"chain{n}")
    wall = bgt.new("Sf", name="wall", value=0)
    masses = [bgt.new("I", name=f"m{i}", value=mass) for i in range(1, n + 1)]
    springs = [bgt.new("C", name=f"s{i}", value=1 / k) for i in range(1, n + 1)]
    dampers = [bgt.new("R", name=f"d{i}", value=c) for i in range(1, n + 1)]
    forces = [bgt.new("0", name=f"f{i}") for i in range(1, n + 1)]
    velocities = [bgt.new("1", name=f"v{i}") for i in range(1, n + 1)]
    relative = [bgt.new("1", name=f"rel{i}") for i in range(1, n + 1)]
    bgt.add(model, wall, *masses, *springs, *dampers, *forces, *velocities, *relative)

    def into(one):
        return one, one.non_inverting

    def out_of(one):
        return one, one.inverting

    bgt.connect(wall, forces[0])
    for i in range(n):
        bgt.connect(forces[i], into(velocities[i]))
        bgt.connect(out_of(velocities[i]), masses[i])
        bgt.connect(forces[i], into(relative[i]))
        bgt.connect(out_of(relative[i]), springs[i])
        bgt.connect(out_of(relative[i]), dampers[i])
        if i:
            bgt.connect(out_of(velocities[i - 1]), forces[i])
    return model


def state_labels(model) -> list[str]:
    """`m3.p`, `s2.q`, ... in the order of model.state_vars (x_0, x_1, ...)."""
    labels = []
    for key in sorted(model.state_vars, key=lambda s: int(s.split("_")[1])):
        component, variable = model.state_vars[key]
        labels.append(f"{component.name}.{variable.split('_')[0]}")
    return labels


def main(argv) -> dict:
    job = json.loads(argv[0])
    from importlib.metadata import version

    import numpy as np
    import scipy
    import sympy
    from BondGraphTools.sim_tools import _bondgraph_to_residuals, _fetch_ic
    from scikits.odes.dae import dae

    n = int(job["N"])
    w0, c0 = time.perf_counter(), time.process_time()
    model = chain(n, job["M"], job["k"], job["c"])
    labels = state_labels(model)
    residual, _ = _bondgraph_to_residuals(model)  # the symbolic reduction and lambdify
    build_s, build_cpu = time.perf_counter() - w0, time.process_time() - c0
    x0 = np.zeros(len(labels))
    x0[labels.index("s1.q")] = -job["x0"]
    if n >= 2:
        x0[labels.index("s2.q")] = job["x0"]
    samples = round(job["t_end"] / job["dt"]) + 1
    t = np.linspace(0.0, job["t_end"], samples)
    X0, DX0 = _fetch_ic(list(x0), None, model, residual, t[0])

    def run():
        solver = dae("ida", residual, rtol=job["rtol"], atol=job["atol"], max_steps=10**7)
        solution = solver.solve(t, X0, DX0)
        if solution.flag < 0:
            raise RuntimeError(f"IDA failed: {solution.message}")
        return solution

    walls, cpus, spent = [], [], 0.0
    while not walls or (len(walls) < job["repeats"] and spent + statistics.median(walls) < job["budget"]):
        c0, s0 = time.process_time(), time.perf_counter()
        solution = run()
        walls.append(time.perf_counter() - s0)
        cpus.append(time.process_time() - c0)
        spent += walls[-1]
    return {"versions": {"BondGraphTools": version("BondGraphTools"), "sympy": sympy.__version__,
                         "numpy": np.__version__, "scipy": scipy.__version__, "scikits.odes": version("scikits.odes"),
                         "python": sys.version.split()[0]},
            "N": n, "build_seconds": build_s, "build_cpu_seconds": build_cpu, "seconds": statistics.median(walls), "min_seconds": min(walls),
            "cpu_seconds": statistics.median(cpus), "repeats": len(walls), "states": labels,
            "t_end": float(solution.values.t[-1]), "final": solution.values.y[-1].tolist(),
            "relations": [str(r) for r in model.constitutive_relations] if n == 1 else None}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
