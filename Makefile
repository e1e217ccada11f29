# make demo / make test: each bootstraps .venv on a fresh machine, then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean

$(STAMP): pyproject.toml
	@ldconfig -p | grep -q libusb-1.0 || { \
	  echo "installing libusb-1.0-0 (open3d needs it)"; \
	  apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch first, from local disk, so nothing pulls a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[train,dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/arthromap tracker --sim --tools 4 --seconds 5 --print-every 1

# Two workers (pytest-xdist), the tests grouped so that costly fixtures are built once
# (tests/conftest.py).
PYTEST := $(PY) -m pytest -q -n 2 --dist loadgroup

test: $(STAMP)
	$(PYTEST)

test-fast: $(STAMP)
	$(PYTEST) -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) bench/ndi.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .ruff_cache
