# `pip install pre-commit && pre-commit install`: ruff lints every commit, as CI does. The code is
# laid out by hand rather than by `ruff format`, which puts each of a kernel launch's arrays on a
# line of its own and turns launch lists and test tables into screens of near-identical lines.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
        args: [--fix]
