# `pip install pre-commit && pre-commit install`: ruff lints and formats every commit, as CI lints.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
        args: [--fix]
      - id: ruff-format
