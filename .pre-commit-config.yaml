# `pip install pre-commit && pre-commit install`: runs on every commit what `python3 dev.py test` runs first:
# `ruff check`, `ruff format --check` and `mypy` (settings in pyproject.toml).
# Keep rev equal to the ruff pin in pyproject.toml's `test` extra, which `python3 dev.py test` uses.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
      - id: ruff-format
  # mypy runs from the project's venv (`source .venv/bin/activate` before committing; `python3 dev.py setup`
  # creates it): the pinned mypy of the `test` extra, with numpy, pluggy, numba, torch, matplotlib, click and
  # gymnasium installed, whose own type information the checks depend on. A mirrors-mypy hook would run in an
  # isolated environment that needs all of those again as additional_dependencies (torch alone is gigabytes)
  # and could drift from the versions `python3 dev.py test` checks against.
  - repo: local
    hooks:
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types_or: [python, toml]  # toml: a change of [tool.mypy] in pyproject.toml re-runs it
        pass_filenames: false  # the whole package, as in dev.py: files = ["safeguard_core"] in [tool.mypy]
