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

## Benchmark: C path against the pure-Python reference; writes bench/results/.
bench: setup
	@$(PY) bench/run_bench.py

clean:
	rm -rf build .pytest_cache bench/results/*.tmp
