# The two entry points of README.md. Both set up a fresh machine on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test check lint bench setup
setup: $(STAMP)

# C sources too: the editable install compiles them (setup.py), so a change needs a rebuild
$(STAMP): pyproject.toml setup.py tools/setup.sh $(wildcard controller/*.c bridge/protocol/*.c bridge/transport/*.c fmu_plant/*.c)
	VENV=$(VENV) tools/setup.sh

run: $(STAMP)
	$(VENV)/bin/fjr run scenarios/paper.toml --out runs/paper

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(PY) -m pytest

# The inner loop: ruff, the layering, and every test that needs no VM, no network namespace (root)
# and no long run (markers vcan / netns / netem / slow; tests/conftest.py marks the netns users).
check: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -m "not slow and not netns and not vcan and not netem"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done
