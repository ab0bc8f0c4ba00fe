# fingerbg_compiler -- every target sets itself up first (scripts/setup.sh).
PY := .venv/bin/python

.PHONY: setup demo test test-c bench clean

setup:
	@bash scripts/setup.sh

## The main job: compile and simulate an example model, print some rows.
demo: setup
	@$(PY) scripts/demo.py

## The test suite (Python stages, compiled models, the C runtime's own test).
test: setup
	@$(PY) -m pytest -q

## Benchmark: C path against the Python reference, scipy, CasADi and JiTCODE, and compile time
## against model size; writes bench/results/.
bench: setup
	@$(PY) -m pip install -q casadi jitcode > .venv/bench-pip.log 2>&1 || echo "(CasADi/JiTCODE not installed: their rows are skipped)"
	@$(PY) bench/run_bench.py
	@$(PY) bench/chain.py

clean:
	rm -rf build .pytest_cache bench/results/*.tmp
