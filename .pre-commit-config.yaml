# The checks .ci/run makes before its tests, on each commit. Every hook runs the tool of the
# project's environment (language: system), so the versions and, for mypy, the dependencies it
# type-checks against are the project's: commit with that environment active, after
#     pip install -e ".[test]" && pip install pre-commit && pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy
        # The packages and settings of pyproject.toml's [tool.mypy], as CI runs it: the whole
        # program, not the committed files alone.
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
      - id: hadolint
        name: hadolint Dockerfile
        entry: hadolint
        language: system
        files: (^|/)Dockerfile$
