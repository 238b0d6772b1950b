# `pip install pre-commit && pre-commit install`: runs `ruff check` (settings in pyproject.toml) on every commit.
# Keep rev equal to the ruff pin in pyproject.toml's `test` extra, which `python3 dev.py test` uses.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
