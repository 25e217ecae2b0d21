# Run before every commit (`pre-commit install`), and by the test suite (tests/test_structure.py):
# the linter, the formatter and the type check, from the project's own environment (the versions
# pinned in requirements.lock), with the settings of pyproject.toml.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: python -m ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: python -m ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (every package, files from pyproject.toml)
        entry: python -m mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
