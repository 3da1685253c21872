# Two commands set everything up on a fresh machine:
#   make demo   - install, start the service and run the end-to-end demo against it
#   make test   - install with the test extras and run the fast test suite
#   (make lint: ruff, as CI runs it)
VENV ?= .venv
PY := $(VENV)/bin/python

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

.PHONY: install demo serve lint test test-slow bench
install: $(VENV)/.installed

demo: install
	$(VENV)/bin/splatpose demo

serve: install
	$(VENV)/bin/splatpose serve

lint: install
	$(VENV)/bin/ruff check .

# one worker per core (at most 4: each builds the shared trained models once, ~0.5 GB)
test: install
	$(PY) -m pytest -q -n auto --maxprocesses 4 --dist worksteal

test-slow: install
	$(PY) -m pytest -q -m slow

bench: install
	$(VENV)/bin/splatpose bench raster
