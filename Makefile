# The two set-up commands: `make demo` (the main job on the embedded sample) and `make test`.
# Each installs what it needs into .venv first (idempotent; reinstalls when pyproject.toml changes).
VENV ?= .venv
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo

.PHONY: demo test lint bench setup clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/citygeo demo -o $(DEMO_DIR)

test: $(STAMP)
	$(VENV)/bin/lint-imports
	$(VENV)/bin/python -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	$(VENV)/bin/python bench/aoi_build.py
	$(VENV)/bin/python bench/render_throughput.py
	$(VENV)/bin/python bench/train_throughput.py
	$(VENV)/bin/python bench/retrieval.py
	$(VENV)/bin/python bench/scale_out.py

clean:
	rm -rf $(DEMO_DIR) .pytest_cache .ruff_cache
