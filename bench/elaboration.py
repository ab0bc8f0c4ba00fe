"""Front-end cost of structure (issue 12, "Linear compile time"): parsing plus elaborating an array
against parsing the same model written out by hand.

The model is models/examples/mass_chain.bg (N masses, springs and dampers, written with arrays,
loops and a reduction).  The hand-written twin is the elaborated model printed back as plain
statements, so both give the same flat model.  For N = 100 and 1,000 (and 10,000 with --large),
each front end is timed (best of 5, CPU time of this process):

    structured: parse_model(text with arrays) + elaborate()
    by hand:    parse_model(text written out) + elaborate()   (elaborate is then a pass through)

Targets: structured / by hand <= 1.2 at N = 1,000, and the structured cost per element at
N = 1,000 <= 1.2 x the cost per element at N = 100.  Results: bench/results/elaboration.md, .json.

    python bench/elaboration.py [--large]
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from fingerbg_compiler.elaborate import elaborate
from fingerbg_compiler.syntax import parse_model

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results"
CHAIN = ROOT / "models" / "examples" / "mass_chain.bg"


def written_out(n: int) -> str:
    """The chain with every element, bond and term written by hand (the bench's baseline)."""
    lines = ["fingerbg 1", "param M = 1.0", "param k = 100.0", "param c = 0.5", "param x0 = 0.1", "Sf wall(f = 0)"]
    for i in range(1, n + 1):
        q0 = "-x0" if i == 1 else ("x0" if i == 2 else "0")
        lines += [f"I m_{i}(mass = M)", f"C s_{i}(stiffness = k, q0 = {q0})", f"R d_{i}(resistance = c)",
                  f"1 v_{i}", f"0 f_{i}", f"1 rel_{i}", f"f_{i} -> v_{i} -> m_{i}", f"f_{i} -> rel_{i} -> s_{i}, d_{i}"]
    lines.append("wall -> f_1")
    lines += [f"v_{i - 1} -> f_{i}" for i in range(2, n + 1)]
    lines.append("output x1 = -s_1.q")
    terms = [f"m_{i}.p^2/(2*M) + k*s_{i}.q^2/2" for i in range(1, n + 1)]
    # A balanced sum, as the reduction builds it (a flat sum of 1,000 terms is a deep tree).
    while len(terms) > 1:
        terms = [f"({a}) + ({b})" for a, b in zip(terms[0::2], terms[1::2])] + (terms[-1:] if len(terms) % 2 else [])
    lines.append(f"output E = {terms[0]}")
    return "\n".join(lines) + "\n"


def best_of(function, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        start = time.process_time()
        function()
        times.append(time.process_time() - start)
    return min(times)


def main() -> None:
    sizes = [100, 1000] + ([10000] if "--large" in sys.argv else [])
    structured_text = CHAIN.read_text()
    rows = []
    sys.setrecursionlimit(100_000)
    for n in sizes:
        plain = written_out(n)
        structured = best_of(lambda: elaborate(parse_model(structured_text, str(CHAIN)), {"N": n}))
        by_hand = best_of(lambda: elaborate(parse_model(plain, "chain_by_hand.bg")))
        elements = 6 * n + 1
        rows.append({"N": n, "elements": elements, "structured_s": structured, "by_hand_s": by_hand,
                     "ratio": structured / by_hand, "structured_us_per_element": 1e6 * structured / elements,
                     "by_hand_us_per_element": 1e6 * by_hand / elements})
    per_element = {r["N"]: r["structured_us_per_element"] for r in rows}
    growth = per_element[1000] / per_element[100]
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "elaboration.json").write_text(json.dumps({"rows": rows, "per_element_growth_100_to_1000": growth},
                                                     indent=2))
    lines = ["# Front end of a structured model against the same model written by hand", "",
             "`python bench/elaboration.py` (mass_chain.bg; CPU time, best of 5; parse + elaborate)", "",
             "| N | elements | structured [ms] | by hand [ms] | structured / by hand | structured [us/element] |",
             "|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['N']} | {r['elements']} | {1e3 * r['structured_s']:.1f} | {1e3 * r['by_hand_s']:.1f} | "
              f"{r['ratio']:.2f} | {r['structured_us_per_element']:.1f} |" for r in rows]
    lines += ["", f"Cost per element, N = 1,000 against N = 100: {growth:.2f} (target <= 1.2); "
              f"structured / by hand at N = 1,000: {rows[1]['ratio']:.2f} (target <= 1.2)."]
    (OUT / "elaboration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
