# quatd — set-up, test and demo.  Everything runs inside .venv (created on first use).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-quick lint bench bench-quick clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,offline,view]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/quatd demo --out benchmarks/results

# every test, in parallel (pytest-xdist): most of the suite waits on daemons, servers and
# browsers rather than computing, so more workers than cores keep both cores busy
# First `quatd compile` for every shipped configuration, two at a time: in a fresh clone the
# Numba cache is empty and the suite's workers and daemons would each compile the same
# kernels at once (47 s here cold, 5 s warm)
JOBS ?= 4
test: $(STAMP)
	ls config/*.toml | xargs -P 2 -n 1 $(VENV)/bin/quatd compile --config
	$(PY) -m pytest -n $(JOBS) --durations=25

# the inner loop: the in-process unit tests (no daemon, server or fresh interpreter, no
# sweep that computes for long)
test-quick: $(STAMP)
	$(PY) -m pytest -n 2 -m "not process and not slow"

# import-linter reads the package from the file system: mirror the installed layout
# (drivers/ is quatd.drivers, config/ is quatd.examples) as symlinks under build/, and check
# the layer contracts of pyproject.toml there
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	rm -rf build/lint && mkdir -p build/lint
	cp -rs $(CURDIR)/quatd build/lint/quatd
	cp -rs $(CURDIR)/drivers build/lint/quatd/drivers
	cp -rs $(CURDIR)/config build/lint/quatd/examples
	cd build/lint && PYTHONPATH=. $(CURDIR)/$(VENV)/bin/lint-imports $(CURDIR)/pyproject.toml

bench: $(STAMP)
	$(PY) benchmarks/kernel.py
	$(PY) benchmarks/pipeline.py
	$(PY) benchmarks/can_codec.py
	$(PY) benchmarks/udp.py
	$(PY) benchmarks/metrics_flood.py
	$(PY) benchmarks/rigid.py
	$(PY) benchmarks/modbus_framing.py
	$(PY) benchmarks/offline.py
	$(PY) benchmarks/commissioning.py
	$(PY) benchmarks/record_roundtrip.py
	$(PY) benchmarks/view.py

bench-quick: $(STAMP)
	$(PY) benchmarks/kernel.py --quick
	$(PY) benchmarks/pipeline.py --quick
	$(PY) benchmarks/can_codec.py --quick
	$(PY) benchmarks/udp.py --quick
	$(PY) benchmarks/metrics_flood.py --quick
	$(PY) benchmarks/rigid.py --quick
	$(PY) benchmarks/modbus_framing.py --quick
	$(PY) benchmarks/offline.py --quick
	$(PY) benchmarks/record_roundtrip.py --quick
	$(PY) benchmarks/view.py --quick
	$(PY) benchmarks/commissioning.py --quick

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache benchmarks/results build
	find . -name __pycache__ -prune -exec rm -rf {} +
