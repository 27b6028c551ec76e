# setloc — the two set-up commands are `make demo` and `make test`; both create .venv when missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
DEMO_DIR ?= runs/demo
VIEW_PORT ?= 8080
FOXGLOVE_PORT ?= 8765

.PHONY: venv demo test test-multihost test-real test-soak test-fast lint format bench clean chromium

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "setloc needs Python >= 3.11"'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m deploy.precompile
	@touch $(STAMP)

venv: $(STAMP)

# the demo: the live view (setloc view) beside the stack while it runs, then the report, and where to
# look (a busy port only costs the live view: its error is in view.log); 300 s for a process to come
# up: on a fresh install the first SIVIA worker compiles its kernels (numba caches them after)
demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	@mkdir -p $(DEMO_DIR)
	@$(VENV)/bin/setloc view --http-port $(VIEW_PORT) --port $(FOXGLOVE_PORT) > $(DEMO_DIR)/view.log 2>&1 & \
	  echo $$! > $(DEMO_DIR)/view.pid
	@echo "while the demo runs: the live map at http://127.0.0.1:$(VIEW_PORT)/ ; the Foxglove app can connect to ws://127.0.0.1:$(FOXGLOVE_PORT)"
	@$(VENV)/bin/setloc up --stack demo --record --quiet --ready-timeout 300 --run-dir $(DEMO_DIR); code=$$?; \
	  kill $$(cat $(DEMO_DIR)/view.pid) 2>/dev/null; rm -f $(DEMO_DIR)/view.pid; exit $$code
	$(VENV)/bin/setloc sim --scenario paris-lap --plot $(DEMO_DIR)/scenario.png > /dev/null
	$(VENV)/bin/setloc report $(DEMO_DIR)
	@echo "the recording in Foxglove: foxglove-studio $(DEMO_DIR)/foxglove.mcap  (or https://app.foxglove.dev: Open local file), then Layouts > Import deploy/foxglove/setloc-layout.json"

# make test spreads its modules over one pytest worker per core (pytest-xdist; a module stays on one
# worker, so its fixtures are built once), then runs the tests marked timing alone (their assertions
# need the CPU to themselves); TEST_WORKERS=0: the first part in one process too
TEST_WORKERS ?= auto
SUITE := not multihost and not realdata and not soak
test: $(STAMP)
	@$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile -m "$(SUITE) and not timing"; a=$$?; \
	$(PY) -m pytest -m "$(SUITE) and timing"; b=$$?; \
	if [ $$a -eq 5 ] || [ $$b -eq 5 ]; then echo "make test: pytest collected no test: failing" >&2; exit 1; fi; \
	[ $$a -eq 0 ] && [ $$b -eq 0 ]

# make test without the tests marked slow (e2e stacks, paris-loop and Hong Kong evaluations)
test-fast: $(STAMP)
	@$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile -m "$(SUITE) and not slow and not timing"; a=$$?; \
	$(PY) -m pytest -m "$(SUITE) and not slow and timing"; b=$$?; \
	if [ $$a -eq 5 ] || [ $$b -eq 5 ]; then echo "make test-fast: pytest collected no test: failing" >&2; exit 1; fi; \
	[ $$a -eq 0 ] && [ $$b -eq 0 ]

# the slower suite: several hosts (Linux network namespaces, root), TLS and access control, a fleet
test-multihost: $(STAMP)
	@$(PY) -m pytest -m multihost tests/multihost; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-multihost: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# the slower suite: integrity on the real drives, each with an error model learned on other data
test-real: $(STAMP)
	@$(PY) -m pytest -m realdata tests; code=$$?; \
	if [ $$code -eq 5 ]; then echo "make test-real: pytest collected no test: failing" >&2; exit 1; fi; exit $$code

# Debian's chromium, for the browser test of the soak suite (root, or sudo; said and skipped otherwise)
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  echo "installing Debian's chromium (the browser test of make test-soak)"; \
	  APT="$$SUDO env DEBIAN_FRONTEND=noninteractive apt-get"; \
	  ( $$APT install -y -q chromium || { $$APT update -q && $$APT install -y -q chromium; } ) >/dev/null 2>&1 \
	  || echo "make chromium: could not install chromium: the browser test will skip"; }

# the slower suite: reliability over minutes of data or of running (sensor outages, router restarts, a
# soak), and the live page in headless Chromium
test-soak: $(STAMP) chromium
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
           bench/real_integrity.py bench/real_width.py bench/range_rates.py bench/realtime.py bench/width.py bench/view.py bench/budget.py \
           bench/hostile_tls.py

# every bench, then docs/RESULTS.md's "Last JSON line" blocks rewritten from their last lines
bench: $(STAMP) chromium
	$(PY) -m pip install --quiet -e '.[test,bench]'
	@mkdir -p runs; for f in $(BENCHES); do echo "== $$f"; \
	  bash -o pipefail -c "$(PY) $$f | tee runs/$$(basename $$f .py).bench.log" || exit 1; done
	$(PY) bench/results.py runs/*.bench.log

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
