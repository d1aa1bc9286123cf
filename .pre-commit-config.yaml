# Optional: `pip install pre-commit && pre-commit install` runs the static gates of
# `make lint` before each commit, with the project's own venv (make install first).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (make lint)
        entry: .venv/bin/ruff check shared services tests benchmarks
        language: system
        pass_filenames: false
        types: [python]
      - id: typos
        name: typos (make lint)
        entry: .venv/bin/typos shared services tests benchmarks docs deploy README.md tasks
        language: system
        pass_filenames: false
      - id: mypy
        name: mypy (make lint)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
