# Two entry points for a fresh machine: `make demo` and `make test`. Each installs what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: install demo test test-unit debian-deps clean

install: $(STAMP) debian-deps

# Debian packages the project uses, installed when missing: rt-tests (cyclictest, the wake-up
# reference of `hil bench`). The vcan runner installs user-mode-linux, kmod, iproute2 itself.
debian-deps:
	@command -v cyclictest >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get install -y -q rt-tests >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q rt-tests >/dev/null 2>&1)) \
	    && echo "installed rt-tests (cyclictest)" \
	    || { echo "make: could not install Debian package rt-tests (cyclictest)" >&2; exit 1; }; \
	  else echo "make: cyclictest missing and not root: run 'sudo apt-get install rt-tests'" >&2; exit 1; fi; }

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/hil demo

# The whole suite. pytest exits 5 when it collected nothing, which fails this target too.
test: install
	$(PY) -m pytest $(PYTEST_ARGS)

test-unit: install
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
