# Two entry points for a fresh machine: `make demo` and `make test`. Each installs what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
PYTEST_ARGS ?=

.PHONY: install demo test test-unit test-vcan debian-deps clean

install: $(STAMP)

# Debian packages the tests and `hil bench` use, installed when missing: rt-tests (cyclictest,
# the wake-up reference of `hil bench`; the demo does not need it). The vcan runner installs
# user-mode-linux, kmod, iproute2 itself.
debian-deps:
	@command -v cyclictest >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get install -y -q rt-tests >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q rt-tests >/dev/null 2>&1)) \
	    && echo "installed rt-tests (cyclictest)" \
	    || { echo "make: could not install Debian package rt-tests (cyclictest)" >&2; exit 1; }; \
	  else echo "make: cyclictest missing and not root: run 'sudo apt-get install rt-tests'" >&2; exit 1; fi; }

# Debian's own python3 makes venvs only with python3-venv (ensurepip): installed when missing.
$(STAMP): pyproject.toml
	@$(PYTHON) -c "import ensurepip, venv" 2>/dev/null || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get install -y -q python3-venv >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q python3-venv >/dev/null 2>&1)) \
	    && echo "installed python3-venv" \
	    || { echo "make: $(PYTHON) cannot make a venv and python3-venv could not be installed" >&2; exit 1; }; \
	  else echo "make: $(PYTHON) cannot make a venv: run 'sudo apt-get install python3-venv'" >&2; exit 1; fi; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/hil demo

VCAN_ARGS ?=

# The whole suite: unit, property, in-process loop, daemon and CLI tests, then the vcan layer
# (separate processes on a real SocketCAN vcan0; in User-Mode Linux where the kernel has no CAN,
# tests/vcan/run.py). Both always run; the target fails if either fails. pytest exits 5 when it
# collected nothing, which fails it too.
test: install debian-deps
	@rc=0; \
	$(PY) -m pytest $(PYTEST_ARGS) || rc=$$?; \
	echo "make test: the vcan layer (tests/vcan/run.py)"; \
	$(PY) tests/vcan/run.py $(VCAN_ARGS) || { s=$$?; [ $$rc -ne 0 ] || rc=$$s; }; \
	if [ $$rc -ne 0 ]; then echo "make test: FAILED (exit status $$rc)" >&2; fi; \
	exit $$rc

# The vcan layer alone, e.g. make test-vcan VCAN_ARGS='-- -k fd -x'
test-vcan: install
	$(PY) tests/vcan/run.py $(VCAN_ARGS)

test-unit: install debian-deps
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
