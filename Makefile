# Two commands: `make demo` and `make test` (see README.md).
# TORCH selects the torch build installed into a venv that has none yet; the default is the
# CPU wheel. GPU users: make demo TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
PY := $(BIN)/python

.PHONY: demo test venv install install-dev lint browser bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

venv: $(PY)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install $(TORCH)

install: venv
	$(PY) -m pip install -q -e .

install-dev: venv
	$(PY) -m pip install -q -e ".[dev]"

demo: install
	$(BIN)/voxeltto demo

lint: install-dev
	$(BIN)/ruff check src tests bench scripts
	$(PY) scripts/check_docs.py

# The viewer test drives headless Chromium. Under CI (CI=true, Debian, root) Debian's package is
# installed when missing; elsewhere the viewer tests are skipped, naming the install command.
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$CI" = "true" ] && command -v apt-get >/dev/null 2>&1 && \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || \
	  echo "note: chromium not installed; viewer tests will be skipped (apt-get install -y chromium)"

test: lint browser
	$(BIN)/pytest -q

bench: install-dev
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache
