# The two set-up commands: `make demo` (the main job on the embedded sample) and `make test`.
# Each installs what it needs into .venv first, exactly the tested versions of requirements.lock
# (idempotent; reinstalls when the lock, pyproject.toml or the set-up script change).
VENV ?= .venv
STAMP := $(VENV)/.installed
DEMO_DIR ?= demo

.PHONY: demo test lint bench setup clean lock test-latest fuzz stress

$(STAMP): requirements.lock requirements-venv.lock pyproject.toml scripts/setup.sh scripts/uv_sources.sh
	VENV=$(VENV) bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/citygeo demo -o $(DEMO_DIR)

test: lint
	bash scripts/browser.sh
	$(VENV)/bin/python -m pytest -q

# Regenerate requirements.lock from pyproject.toml's ranges (uv pip compile); commit it with the change.
lock:
	bash scripts/lock.sh

# The newest versions the ranges allow, in .venv-latest, then the suite: finds the next break before users
# do. Not part of .ci/run.
test-latest:
	bash scripts/test_latest.sh

# The readers, the config loader, pose tables, PNGs, exports and every file of an index (tests/test_fuzz_index.py)
# under the long fuzz profile
# (tests/helpers/fuzzing.py: 1500 cases per target, random seeds; failures are kept in .hypothesis/ and replayed
# first; `make test` runs the short ci profile), then every command's -o against a user's folder, a file, /, its
# own input, the folder holding its input and a symlink (scripts/output_fuzz.py: nothing may change). Then every
# CityJSON object written from every tests/data input against the whole 2.0.2 schema (a few minutes; `make test`
# validates every object by its type's schema and the whole schema on a sample).
fuzz: $(STAMP)
	CITYGEO_FUZZ=long $(VENV)/bin/python -m pytest -q tests/test_fuzz.py tests/test_fuzz_index.py --hypothesis-show-statistics
	$(VENV)/bin/python scripts/output_fuzz.py
	CITYGEO_SCHEMA=full $(VENV)/bin/python -m pytest -q tests/test_cityjson_schema.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	$(VENV)/bin/python bench/aoi_build.py
	$(VENV)/bin/python bench/render_throughput.py
	$(VENV)/bin/python bench/train_throughput.py
	$(VENV)/bin/python bench/retrieval.py
	$(VENV)/bin/python bench/scale_out.py
	$(VENV)/bin/python bench/locate.py

# The localization and rendering paths run again and again beside busy processes (some in their own
# sessions); a child whose CPU time stays flat for 90 s is a hang (issue 26, docs/threads.md). STRESS_ROUNDS runs
# of each path.
STRESS_ROUNDS ?= 6
stress: $(STAMP)
	$(VENV)/bin/python bench/stress_hang.py --rounds $(STRESS_ROUNDS)

clean:
	rm -rf $(DEMO_DIR) .pytest_cache .ruff_cache .venv-latest
