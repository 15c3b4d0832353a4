# pre-commit install   (then the hooks run on every commit; all files: pre-commit run --all-files)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7  # keep in step with the ruff of the dev extra
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format

  - repo: local
    hooks:
      # One script runs both: import-linter's layers contract and mypy, on a staged install
      # (agents/ and baselines/ are installed as etc_gym.agents and etc_gym.baselines).
      - id: mypy-and-lint-imports
        name: mypy and lint-imports (tools/check_types.sh)
        entry: bash tools/check_types.sh
        language: system
        types: [python]
        pass_filenames: false
        require_serial: true
