# The two commands a new machine needs: `make demo` (the in-process line) and `make test`.
# Both create the virtual environment in .venv first (Python 3.11+, packages from PyPI).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $@

demo: $(VENV)/.installed
	$(BIN)/linecal demo

test: $(VENV)/.installed
	$(BIN)/python -m pytest -q

lint: $(VENV)/.installed
	$(BIN)/ruff check .
	$(BIN)/mypy linecal shared services stations

bench: $(VENV)/.installed
	$(BIN)/python bench/fits.py

clean:
	rm -rf $(VENV) build *.egg-info
