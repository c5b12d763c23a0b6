# Two entry points for a fresh machine: `make demo` and `make test`. Each installs what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: install demo test test-unit test-vcan debian-deps clean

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

VCAN_ARGS ?=

# The whole suite of unit, property, in-process loop, daemon and CLI tests. pytest exits 5 when
# it collected nothing, which fails this target too.
# NOT YET HERE: the vcan layer (issue 5). In User-Mode Linux on this project's machines its
# process-level tests do not hold their rate and its candump test drops frames under load, so it
# would make this target fail at random; it runs with `make test-vcan`, and this target says so.
test: install
	$(PY) -m pytest $(PYTEST_ARGS)
	@echo "make test: the vcan layer (tests/vcan) was NOT run: it is not yet reliable in User-Mode Linux here (issue 5); run 'make test-vcan'" >&2

# The vcan layer alone, e.g. make test-vcan VCAN_ARGS='-- -k fd -x'
test-vcan: install
	$(PY) tests/vcan/run.py $(VCAN_ARGS)

test-unit: install
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
