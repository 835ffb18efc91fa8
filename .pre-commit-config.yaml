# pre-commit hooks that use the tools already installed by `pip install -e ".[test]"`
# (language: system): no hook repository is downloaded and nothing is fetched when a hook runs.
#   pre-commit install        # once per clone
#   pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        files: ^(src|tests|bench)/
      - id: mypy
        name: mypy (pyproject.toml configuration)
        entry: mypy
        language: system
        types: [python]
        files: ^src/
        pass_filenames: false
