# `pip install pre-commit && pre-commit install`: runs on every commit what `python3 dev.py test` runs first:
# `ruff check` and `ruff format --check` (settings in pyproject.toml).
# Keep rev equal to the ruff pin in pyproject.toml's `test` extra, which `python3 dev.py test` uses.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
