# handtrack: `make test` and `make demo` set everything up from a fresh clone.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
KERNELS := $(VENV)/.kernels

.PHONY: venv test lint bench demo clean

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=/path/to/python3.11" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# numba compiles the fusion's loops once into its cache (about 30 s of CPU on a fresh clone)
$(KERNELS): $(STAMP) $(wildcard common/*_kernel.py) common/occluders.py common/kernel_loader.py
	$(PY) -m common.kernel_loader
	@touch $(KERNELS)

venv: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check common services sim tests bench

test: lint $(KERNELS)
	$(PY) -m pytest -q

bench: $(KERNELS)
	$(PY) -m bench.run --json bench.json

demo: $(KERNELS)
	$(PY) -m services.demo

clean:
	rm -rf $(VENV) bench.json .pytest_cache .ruff_cache demo.mcap demo-summary.json demo-logs
