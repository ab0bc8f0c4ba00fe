"""The main job until the finger model lands: compile an example, simulate it, print rows."""
import sys
import time
from pathlib import Path

import fingerbg_compiler as fb

root = Path(__file__).resolve().parent.parent
model_path = root / "models" / "examples" / (sys.argv[1] if len(sys.argv) > 1 else "mass_spring_damper.bg")

start = time.perf_counter()
model = fb.compile(model_path)
compiled = time.perf_counter() - start
print(f"compiled {model_path.relative_to(root)}: {len(model.state_names)} states "
      f"({'cache hit' if model.library.from_cache else 'built'}, {compiled:.2f} s)")

start = time.perf_counter()
result = model.simulate(t_end=10.0, dt=0.5, rtol=1e-8, atol=1e-10)
elapsed = time.perf_counter() - start
print(f"simulated 10 s in {elapsed * 1e3:.2f} ms: {result.stats['steps']} steps, "
      f"{result.stats['rhs_evals']} RHS evaluations")
names = ("t",) + result.names
print("  ".join(f"{n:>12}" for n in names))
for i in range(0, len(result.t), 2):
    print("  ".join(f"{result[n][i]:12.6g}" for n in names))
