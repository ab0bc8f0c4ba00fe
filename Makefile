# fingerbg_compiler -- every target sets itself up first (scripts/setup.sh).
PY := .venv/bin/python

.PHONY: setup demo test test-fast test-c bench docs clean

setup:
	@bash scripts/setup.sh

## The main job: scenario 1 on the 3-D finger (EDC + EIP pulled with a ramped force): compiles the
## model, simulates it, prints the joint angles and writes CSV and PNG plots to results/.
demo: setup
	@$(PY) models/finger/scenarios/scenario1_extensors.py --variant 3d --out results

## The test suite (Python stages, compiled models, the C runtime's own test).
test: setup
	@$(PY) -m pytest -q

## The fast loop for contributors: everything but the finger models (markers finger, slow_finger) and
## the tests long by nature (marker slow: subprocesses, Dask clusters, wheel and C builds, long runs; the
## list and reasons are in tests/conftest.py).  `make test` runs them all.
## Set FINGERBG_CACHE to a folder of your own so that reruns load the compiled models from it.  It runs
## on every core (pytest-xdist, a file's tests on one worker, so its module fixtures are built once).
test-fast: setup
	@$(PY) -m pytest -q -m "not finger and not slow_finger and not slow" -n auto --dist loadfile

## Benchmark: the C path against the Python reference, scipy, CasADi and JiTCODE on the examples, the
## finger models and the chain family, side by side in one run (bench/results/bench.md, bench.json), MuJoCo
## on the FDP task (mujoco.md) and BondGraphTools on the mass-spring-damper chain (bgt.md), then compile
## time against model size (compile_scaling.md), the cost of a short simulate() call before and after the
## solver's workspace (call_overhead.md), CVODE's BDF settings per model class (solver_settings.md), the
## front end's cost of arrays against a model written out (elaboration.md) and the generated LU against
## KLU (genlu.md).
## Development: make bench BENCH_ARGS=--quick
## (or --only finger, --only mujoco, --only bgt, --chain 1,4; see bench/run_bench.py).
bench: setup
	@$(PY) -m pip install -q casadi jitcode > .venv/bench-pip.log 2>&1 || echo "(CasADi/JiTCODE not installed: their rows are skipped)"
	@$(PY) -m pip install -q mujoco >> .venv/bench-pip.log 2>&1 || echo "(MuJoCo not installed: its bench is skipped)"
	@$(PY) bench/bgt_chain.py --setup > .venv/bench-bgt.log 2>&1 || echo "(BondGraphTools' venv not set up: its rows are skipped; .venv/bench-bgt.log)"
	@$(PY) bench/run_bench.py $(BENCH_ARGS)
	@$(PY) bench/chain.py
	@$(PY) bench/ensemble.py
	@$(PY) bench/call_overhead.py
	@$(PY) bench/solver_settings.py
	@$(PY) bench/elaboration.py
	@$(PY) bench/genlu.py

## The API reference, generated from the docstrings with pdoc into build/api/ (open build/api/index.html);
## tests/test_docs.py builds the same pages. The design and the tutorial are docs/design.md, docs/tutorial.md.
docs: setup
	@$(PY) -m pdoc -o build/api fingerbg_compiler fingerbg_compiler.builder fingerbg_compiler.errors \
		fingerbg_compiler.simulation
	@echo "build/api/index.html"

clean:
	rm -rf build .pytest_cache bench/results/*.tmp
