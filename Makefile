# Two entry points for a fresh machine: `make demo` and `make test`. Each installs what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
# The unit suite runs on PYTEST_WORKERS processes (pytest-xdist; 0 = in this process, no workers),
# whole files to a worker (--dist loadfile): a module's shared set-up (a fleet of daemons, a
# recorded run its tests read) is made once, and its tests keep their order (docs/testing.md).
# The tests marked realtime (a loop run in real time, asserted on: the demo end to end) run after
# them, alone: beside another worker the demo's loop had its schedule slip 129 ms once (latching
# schedule_slip and a stop), which no user running the demo alone meets.
PYTEST_WORKERS ?= 2
PYTEST_XDIST   := -n $(PYTEST_WORKERS) --dist loadfile
PYTEST_ARGS ?=
comma  := ,

.PHONY: install demo test test-unit test-vcan fuzz debian-deps clean

install: $(STAMP)

# $(call deb_package,TEST,PACKAGE,WHAT): when the shell command TEST fails, install the Debian
# PACKAGE (as root, with apt-get; an update first if the install alone fails), else stop naming it.
define deb_package
	@$(1) >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get install -y -q $(2) >/dev/null 2>&1 || \
	     (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q $(2) >/dev/null 2>&1)) \
	    && echo "installed $(2) ($(3))" \
	    || { echo "make: could not install Debian package $(2) ($(3))" >&2; exit 1; }; \
	  else echo "make: $(3) missing and not root: run 'sudo apt-get install $(2)'" >&2; exit 1; fi; }
endef

# Debian packages the tests and `hil bench` use, installed when missing: rt-tests (cyclictest,
# the wake-up reference of `hil bench`; the demo does not need it). The vcan runner installs
# user-mode-linux, kmod, iproute2 itself.
debian-deps:
	$(call deb_package,command -v cyclictest,rt-tests,cyclictest)

# Debian's own python3 makes venvs only with python3-venv (ensurepip): installed when missing.
# The record hand-off (logs/_handoff.c), the frame codecs (drivers/_frames.c) and the drive protocols'
# exchange (drivers/_drives.c) are compiled at install: a C compiler and Python's headers.
$(STAMP): pyproject.toml logs/_handoff.c drivers/_frames.c drivers/_drives.c
	$(call deb_package,$(PYTHON) -c 'import ensurepip; import venv',python3-venv,venv for $(PYTHON))
	$(call deb_package,command -v cc,gcc,a C compiler)
	$(call deb_package,$(PYTHON) -c 'import os$(comma) sys$(comma) sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"]$(comma) "Python.h")))',python3-dev,Python headers for $(PYTHON))
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/hil demo

VCAN_ARGS ?=

# The whole suite: ruff (a lint error fails it too), unit, property, in-process loop, daemon and CLI tests, then the vcan layer
# (separate processes on a real SocketCAN vcan0; in User-Mode Linux where the kernel has no CAN,
# tests/vcan/run.py). Both always run; the target fails if either fails. pytest exits 5 when it
# collected nothing, which fails it too.
test: install debian-deps
	@rc=0; \
	echo "make test: ruff (pyproject.toml [tool.ruff])"; \
	$(VENV)/bin/ruff check . || rc=$$?; \
	$(PY) -m pytest $(PYTEST_XDIST) -m "not realtime" $(PYTEST_ARGS) || { s=$$?; [ $$rc -ne 0 ] || rc=$$s; }; \
	echo "make test: the real-time runs, alone (pytest -m realtime)"; \
	$(PY) -m pytest -m realtime $(PYTEST_ARGS) || { s=$$?; [ $$rc -ne 0 ] || rc=$$s; }; \
	echo "make test: the vcan layer (tests/vcan/run.py)"; \
	$(PY) tests/vcan/run.py $(VCAN_ARGS) || { s=$$?; [ $$rc -ne 0 ] || rc=$$s; }; \
	if [ $$rc -ne 0 ]; then echo "make test: FAILED (exit status $$rc)" >&2; fi; \
	exit $$rc

# The vcan layer alone, e.g. make test-vcan VCAN_ARGS='-- -k fd -x'; REPEAT=N runs it N times,
# each in a new guest, and prints a line a run (docs/testing.md).
REPEAT ?= 1
test-vcan: install
	$(PY) tests/vcan/run.py --repeat $(REPEAT) $(VCAN_ARGS)

test-unit: install debian-deps
	$(PY) -m pytest -m "not slow and not realtime" $(PYTEST_XDIST) $(PYTEST_ARGS) && \
	$(PY) -m pytest -m "realtime and not slow" $(PYTEST_ARGS)

# The fuzz layer (tests/hil/test_fuzz.py) at length: FUZZ_EXAMPLES examples a property (the normal
# suite runs 40), e.g. make fuzz FUZZ_EXAMPLES=20000. Random each run; a failure prints the
# example that found it, which hypothesis keeps in .hypothesis/ and tries first next time.
FUZZ_EXAMPLES ?= 3000
fuzz: install
	HIL_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(PY) -m pytest -q tests/hil/test_fuzz.py $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
