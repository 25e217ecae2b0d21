# The two commands of the README. Each sets up what it needs (./.venv, system libraries) first.
PY := .venv/bin/python

.PHONY: run test setup clean

.venv/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

setup: .venv/.installed

run: setup
	$(PY) -m datagen $(ARGS)

test: setup
	$(PY) -m pytest $(PYTEST_ARGS)

clean:
	rm -rf outputs .pytest_cache
