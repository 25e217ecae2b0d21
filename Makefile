# The two commands of the README. Each sets up what it needs (./.venv, system libraries) first.
# `make lock` re-resolves requirements.lock (the exact versions setup installs) and tests them.
PY := .venv/bin/python

.PHONY: run test lint setup lock clean

.venv/.installed: pyproject.toml requirements.lock scripts/setup.sh scripts/lockfile.py
	bash scripts/setup.sh

setup: .venv/.installed

run: setup
	$(PY) -m datagen $(ARGS)

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

# ruff, ruff format and mypy alone (tests/test_structure.py runs all three within `make test`;
# .pre-commit-config.yaml runs them before a commit)
lint: setup
	$(PY) -m ruff check . && $(PY) -m ruff format --check . && $(PY) -m mypy

lock:
	bash scripts/lock.sh

clean:
	rm -rf outputs .pytest_cache
