# handtrack: `make test` and `make demo` set everything up from a fresh clone.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test lint bench demo clean

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found; set PYTHON=/path/to/python3.11" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check common services sim tests bench

test: lint
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench.run --json bench.json

demo: $(STAMP)
	$(PY) -m services.demo

clean:
	rm -rf $(VENV) bench.json .pytest_cache .ruff_cache demo.mcap demo-summary.json demo-logs
