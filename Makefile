# Two commands on a fresh machine: `make demo` (set up .venv, train the main job) and `make test` (lint + tests).
# torch==2.13.0 is installed first: a bare torch requirement in a fresh venv pulls a multi-GB CUDA build.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[test]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/csql train --task multigoal

test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest
