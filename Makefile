# All set-up on a fresh machine: `make run` (the main job, default config) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# pytest processes (pytest-xdist; a test file stays on one, so its module fixtures are built once;
# files start in the order tests/conftest.py gives them, the longest first, not by test count)
TEST_WORKERS ?= 2

.PHONY: run test lint evaluate bench clean browser

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,ray]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) scripts/continual_train.py $(ARGS)

evaluate: $(STAMP)
	$(PY) scripts/evaluate.py $(ARGS)

# the headless browser of the cluster-gallery test (tests/eval/test_gallery.py): Debian's chromium
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || { \
	  SUDO=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq chromium; }

lint: $(STAMP)
	$(PY) -m ruff check caps_rl scripts tests
	$(PY) -m ruff format --check caps_rl scripts tests

test: lint browser
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder $(ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

clean:
	rm -rf $(VENV) outputs runs wandb
