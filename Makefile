# The two commands of the README. Each sets up what it needs (./.venv, system libraries) first.
# `make lock` re-resolves requirements.lock (the exact versions setup installs) and tests them.
PY := .venv/bin/python

.PHONY: run test setup lock clean

.venv/.installed: pyproject.toml requirements.lock scripts/setup.sh scripts/lockfile.py
	bash scripts/setup.sh

setup: .venv/.installed

run: setup
	$(PY) -m datagen $(ARGS)

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

lock:
	bash scripts/lock.sh

clean:
	rm -rf outputs .pytest_cache
