# setloc — the two set-up commands are `make demo` and `make test`; both create .venv when missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEMO_DIR ?= runs/demo

.PHONY: venv demo test test-multihost test-real test-soak test-fast lint format bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "setloc needs Python >= 3.11"'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	$(VENV)/bin/setloc up --stack demo --record --quiet --run-dir $(DEMO_DIR)
	$(VENV)/bin/setloc sim --scenario paris-lap --plot $(DEMO_DIR)/scenario.png > /dev/null
	$(VENV)/bin/setloc report $(DEMO_DIR)

test: $(STAMP)
	@$(PY) -m pytest; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# make test without the tests marked slow (e2e stacks, paris-loop and Hong Kong evaluations)
test-fast: $(STAMP)
	@$(PY) -m pytest -m "not slow and not multihost"; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-fast: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# the slower suite: several hosts (Linux network namespaces, root), TLS and access control, a fleet
test-multihost: $(STAMP)
	@$(PY) -m pytest -m multihost tests/multihost; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-multihost: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# the slower suite: integrity on the real drives, each with an error model learned on other data
test-real: $(STAMP)
	@$(PY) -m pytest -m realdata tests; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-real: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# the slower suite: reliability over minutes of data or of running (sensor outages, router restarts, a soak)
test-soak: $(STAMP)
	@$(PY) -m pytest -m soak -s tests; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-soak: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# ruff, then the import layering contracts of .importlinter (no cache directory left behind)
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports --no-cache

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

BENCHES := bench/bus_latency.py bench/sivia_gps.py bench/positioner.py bench/horizon.py bench/predictor.py bench/fleet.py \
           bench/real_integrity.py bench/realtime.py bench/width.py

# every bench, then docs/RESULTS.md's "Last JSON line" blocks rewritten from their last lines
bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	@mkdir -p runs; for f in $(BENCHES); do echo "== $$f"; \
	  bash -o pipefail -c "$(PY) $$f | tee runs/$$(basename $$f .py).bench.log" || exit 1; done
	$(PY) bench/results.py runs/*.bench.log

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
