"""The case files (package data `jisph.cases`: pyproject.toml maps this folder there).

Read them with `importlib.resources.files("jisph.cases")` (see `jisph._data.CASES_DIR`); this
folder holds no code.
"""
